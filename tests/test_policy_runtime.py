"""The deployment runtime: realignment into C0 and back, query rate, delay, batched prediction."""

import dataclasses

import numpy as np
import pytest
import torch

from policy_helpers import TINY
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.geometry import random_rotation
from rcmact_cli.policy.checkpoint import save_checkpoint
from rcmact_cli.policy.data import from_targets
from rcmact_cli.policy.modeling import ACTModel
from rcmact_cli.policy.runtime import RUNTIMES, Policy, RuntimeConfig, frozen_chunk, latent_generator

# The paper's runtime without inference delay: the buffer's mechanics alone.
PLAIN = dataclasses.replace(RUNTIMES["paper"], inference_delay_ms=0.0)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    m = ACTModel(TINY, 5, 5, 2)
    stats = {"qpos_mean": [5, 4, 3, 0, 0.5], "qpos_std": [2, 2, 1, 0.1, 0.5], "action_mean": [5, 4, 3, 0, 0.5],
             "action_std": [2, 2, 1, 0.1, 0.5], "image_mean": [0.5] * 3, "image_std": [0.2] * 3}
    p = tmp_path_factory.mktemp("ck") / "best.pt"
    save_checkpoint(p, {"policy_config": dataclasses.asdict(TINY), "model": m.state_dict(), "stats": stats,
                        "cameras": ["left", "right"], "rate_hz": 15.0, "state_dim": 5, "action_dim": 5,
                        "method": "RCM-ACT"})
    return p


def obs(q, seed=0):
    rng = np.random.default_rng(seed)
    return {"qpos": np.asarray(q, float),
            "images": {c: rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for c in ("left", "right")}}


def test_realignment_round_trip_and_act_maps_back_to_the_robot_frame(ckpt):
    rng = np.random.default_rng(3)
    R, d = random_rotation(rng, 30.0), np.array([1.0, -2.0, 0.5])
    pol = Policy.load(ckpt, PLAIN)
    pol.reset(transform=(R, d))
    q_c0 = np.array([5.0, 4.0, 3.0, 0.2, 1.0])
    q_robot = q_c0.copy()
    q_robot[:3] = R @ q_c0[:3] + d  # p_robot = R p_C0 + d
    assert np.allclose(pol.to_c0(q_robot), q_c0) and np.allclose(pol.to_robot(q_c0), q_robot)
    o = obs(q_robot)
    target = pol.act(o, 0.0)
    chunk = pol.predict_chunk(q_c0[None], {c: im[None] for c, im in o["images"].items()})[0]  # (K, 5) in C0
    expect = chunk[0].copy()
    expect[:3] = R @ chunk[0, :3] + d
    assert np.allclose(target, expect)
    assert target[3] == pytest.approx(chunk[0, 3])  # theta and gripper are not rotated
    # the same scene in an identity-calibrated episode gives the C0 answer directly
    pol.reset()
    assert np.allclose(pol.act(obs(q_c0), 0.0), chunk[0])


def test_query_rate_is_separate_from_the_control_rate(ckpt):
    pol = Policy.load(ckpt, PLAIN)
    calls = []
    real = pol.predict_chunk
    pol.predict_chunk = lambda q, im, z=None: calls.append(1) or real(q, im, z)
    pol.reset()
    for i in range(9):  # 15 Hz control for 0.6 s -> queries at 0, 0.2, 0.4
        pol.act(obs([5, 4, 3, 0, 0]), i / 15.0)
    assert len(calls) == 3
    assert len(pol.buffer.chunks) == 3


def test_ensembling_blends_chunks_and_none_uses_the_latest(ckpt):
    outs = {}
    for w in ("exp", "none"):
        pol = Policy.load(ckpt, dataclasses.replace(PLAIN, query_hz=15.0, weighting=w))
        pol.reset()
        outs[w] = [pol.act(obs([5, 4, 3, 0, 0], seed=i), i / 15.0) for i in range(3)]
    assert np.allclose(outs["exp"][0], outs["none"][0])  # one chunk: identical
    assert not np.allclose(outs["exp"][2], outs["none"][2])  # three chunks: blended


def test_inference_delay_holds_the_pose_until_the_chunk_arrives(ckpt):
    pol = Policy.load(ckpt, dataclasses.replace(PLAIN, inference_delay_ms=100.0))
    pol.reset()
    q = np.array([5.0, 4.0, 3.0, 0.0, 0.0])
    assert np.allclose(pol.act(obs(q), 0.0), q)
    assert not np.allclose(pol.act(obs(q), 0.1), q)


def test_observation_errors(ckpt):
    pol = Policy.load(ckpt)
    with pytest.raises(InputError, match="lacks camera"):
        pol.act({"qpos": np.zeros(5), "images": {"left": np.zeros((24, 32, 3), np.uint8)}}, 0.0)
    pol.reset()
    with pytest.raises(InputError, match="uint8"):
        pol.act({"qpos": np.zeros(5), "images": {c: np.zeros((24, 32, 3)) for c in ("left", "right")}}, 0.0)
    with pytest.raises(InputError, match="qpos must be"):
        pol.predict_chunk(np.zeros((2, 3)), {})


def test_named_runtimes_are_the_documented_settings_and_label_their_changes():
    paper, ours = RUNTIMES["paper"], RUNTIMES["rcmact"]
    assert (paper.weighting, paper.m, paper.n_chunks, paper.gripper) == ("exp", 0.8, 3, "continuous")
    assert (paper.query_hz, paper.control_hz, paper.inference_delay_ms) == (5.0, 15.0, 80.0)  # Sec. IV-A
    assert (ours.weighting, ours.n_chunks, ours.gripper, ours.gripper_close_above, ours.gripper_open_below) == \
        ("act", 15, "binary", 0.15, 0.5)
    assert paper.label() == "paper" and ours.label() == "rcmact"
    assert dataclasses.replace(paper, m=0.6).label() == "paper (m 0.6)"
    assert (ours.safety, paper.safety) == (True, False)  # deployed through the filter; the paper has none
    assert dataclasses.replace(ours, safety=False).label() == "rcmact (safety off)"
    for bad in ({"weighting": "avg"}, {"n_chunks": 0}, {"gripper": "soft"}, {"m": 0.0}, {"name": "mine"}):
        with pytest.raises(InputError):
            dataclasses.replace(paper, **bad)


def test_the_binary_runtime_sends_the_gripper_as_a_state(ckpt):
    blended = Policy.load(ckpt, PLAIN)
    binary = Policy.load(ckpt, dataclasses.replace(PLAIN, gripper="binary", gripper_close_above=0.15,
                                                   gripper_open_below=0.5))
    for t in range(6):
        a, b = blended.act(obs([5, 4, 3, 0, 0], seed=t), t / 15.0), binary.act(obs([5, 4, 3, 0, 0], seed=t), t / 15.0)
        assert np.array_equal(a[:4], b[:4]) and b[4] in (0.0, 1.0)
        assert b[4] == (1.0 if binary.gripper in ("closed", "armed") else 0.0)


@pytest.mark.parametrize("keypoints", [0, 4])
def test_the_frozen_chunk_gives_the_eager_models_numbers_at_any_batch_size(keypoints):
    torch.manual_seed(0)
    m = ACTModel(dataclasses.replace(TINY, keypoints=keypoints), 5, 5, 2).eval()
    frozen = frozen_chunk(m)
    g = torch.Generator().manual_seed(1)
    for b in (1, 3):
        q = torch.randn(b, 5, generator=g)
        img = torch.randint(0, 256, (b, 2, 24, 32, 3), generator=g, dtype=torch.uint8)
        z = torch.zeros(b, TINY.latent_dim)
        with torch.no_grad():
            want = m(q, img)[0]  # (B, K, A) at z = 0
            drawn = torch.randn(b, TINY.latent_dim, generator=g)
            want_drawn = m(q, img, latent=drawn)[0]
        got = frozen(q, img, z)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(frozen(q, img, drawn), want_drawn, rtol=1e-6, atol=1e-6)
        assert not torch.allclose(want_drawn, want)  # the latent reaches the chunk
    q[0, 0] += 1.0  # a different input gives a different chunk: the trace did not bake its example in
    assert not torch.allclose(frozen(q, img, z), want)


def test_predict_chunk_is_the_models_chunk_denormalised(ckpt):
    pol = Policy.load(ckpt)
    q = np.array([[5.0, 4.0, 3.0, 0.0, 0.5], [6.0, 3.0, 2.0, 0.1, 0.0]])
    o = obs(q[0])["images"]
    pred = pol.predict_chunk(q, {c: np.stack([v, v[::-1]]) for c, v in o.items()})  # (2, K, 5)
    img = torch.as_tensor(pol._images({c: np.stack([v, v[::-1]]) for c, v in o.items()}, batched=True))
    qn = torch.as_tensor((q - pol.q_mean) / pol.q_std, dtype=torch.float32)
    with torch.no_grad():
        raw = pol.model(qn, img)[0].double().numpy()
    want = from_targets(raw * pol.a_std + pol.a_mean, q, pol.config.action_mode)  # (2, K, 5) in C0
    np.testing.assert_allclose(pred, want, rtol=1e-5, atol=1e-5)


def test_a_sampled_latent_is_drawn_per_query_from_the_episode_seed(ckpt):
    sample = dataclasses.replace(PLAIN, latent="sample")
    assert RUNTIMES["paper"].latent == RUNTIMES["rcmact"].latent == "zero"
    assert sample.label() == "paper (inference_delay_ms 0, latent sample)"
    with pytest.raises(InputError, match="latent"):
        dataclasses.replace(PLAIN, latent="mean")

    def targets(runtime, seed, record=None):
        pol = Policy.load(ckpt, runtime)
        if record is not None:
            real = pol.predict_chunk
            pol.predict_chunk = lambda q, im, z=None: record.append(z) or real(q, im, z)
        pol.reset(seed=seed)
        return np.stack([pol.act(obs([5, 4, 3, 0, 0], seed=i), i / 15.0) for i in range(7)])

    drawn = []
    a = targets(sample, [1000, 3], drawn)
    assert np.array_equal(a, targets(sample, [1000, 3]))  # the same episode seed: the same targets
    assert not np.allclose(a, targets(sample, [1000, 4]))
    assert not np.allclose(a, targets(PLAIN, [1000, 3]))  # z = 0 is another policy's answer
    zeros = []
    assert np.array_equal(targets(PLAIN, [1000, 3], zeros), targets(PLAIN, None))  # z = 0 ignores the seed
    assert zeros == [None] * 3  # queries at 0, 0.2, 0.4 s, each at z = 0
    # one standard-normal draw (1, L) per query, in order, from the seed's own stream
    rng = latent_generator([1000, 3])
    assert len(drawn) == 3
    for z in drawn:
        np.testing.assert_array_equal(z, rng.standard_normal((1, TINY.latent_dim)))
    assert not np.array_equal(drawn[0], np.random.default_rng([1000, 3]).standard_normal((1, TINY.latent_dim)))
    pol = Policy.load(ckpt, sample)
    pol.reset(seed=[1000, 3])
    first = pol.act(obs([5, 4, 3, 0, 0]), 0.0)
    pol.reset(seed=[1000, 3])  # reset restarts the stream
    assert np.array_equal(pol.act(obs([5, 4, 3, 0, 0]), 0.0), first)
