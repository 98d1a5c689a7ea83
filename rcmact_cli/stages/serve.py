"""Serve: a trained policy over a websocket, for a rig whose control stack runs elsewhere.

The paper's split (Sec. IV-A): inference on a GPU laptop, the robot's ROS stack sending
observations and applying the targets (policy at 5 Hz, control at 15 Hz). `rcmact serve RUN`
is the laptop side: per connection it holds one episode's calibration, solved from the
fiducial touches the client sends at "reset" exactly as `rcmact calibrate` and
`rcmact simulate rollout` solve it, and one `Policy` with its action buffer; every "act" (time,
proprio, stereo frames) returns the target for that time, querying the model when a query is
due. The messages are in `rcmact_cli/policy/wire.py` and docs/formats.md.
"""

from __future__ import annotations

import logging
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core.config import doc, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.core.runs import CHECKPOINTS, episode_calibration, read_run
from rcmact_cli.policy import wire as W
from rcmact_cli.policy.runtime import RUNTIMES, RuntimeConfig

log = logging.getLogger("rcmact.serve")


@dataclass(frozen=True)
class ServeConfig:
    run: Path = doc(help="Training run directory to serve.")
    host: str = doc("127.0.0.1", help="Address to listen on (0.0.0.0: every interface).")
    port: int = doc(8765, help="TCP port (0: any free port).")
    checkpoint: str = doc("best", help="Which checkpoint of the run is served: best (lowest validation "
                                      "loss) or last (the end of training).")
    runtime: RuntimeConfig = doc(RUNTIMES["rcmact"], help="How the policy is deployed (policy/runtime.py "
                                 "RUNTIMES): rates, buffer, gripper; the control rate is the client's.")

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ConfigError("port", self.port, "port must be in 0..65535")
        if self.checkpoint not in CHECKPOINTS:
            raise ConfigError("checkpoint", self.checkpoint, f"use one of {', '.join(CHECKPOINTS)}")


class PolicyService:
    """The served run: its checkpoint, loaded once, and what a client needs to know about it."""

    def __init__(self, cfg: ServeConfig):
        from rcmact_cli.policy.checkpoint import load_checkpoint

        self.cfg = cfg
        self.run_info = read_run(cfg.run, cfg.checkpoint)
        self.data = load_checkpoint(self.run_info["checkpoint"])
        self.checkpoint_record = F.input_record(self.run_info["checkpoint"])
        probe = self.new_policy()
        ref = self.run_info["reference"]
        self.hello = {
            "type": W.HELLO, "protocol": W.PROTOCOL, "rcmact_version": __version__,
            "run": str(cfg.run), "method": self.run_info["config"].get("method"),
            "checkpoint": self.checkpoint_record, "cameras": list(probe.cameras),
            "image_size": list(probe.image_size), "state_dim": probe.state_dim,
            "rate_hz": probe.rate_hz, "chunk": probe.chunk, "runtime": to_jsonable(cfg.runtime),
            "calibrated": self.run_info["calibrated"], "fiducials": self.run_info["fiducials"],
            "reference": None if ref is None else {"ids": np.asarray(sorted(ref), np.int64),
                                                    "p": np.stack([ref[i] for i in sorted(ref)])},
            "phantom_id": self.run_info["phantom_id"]}

    def new_policy(self):
        from rcmact_cli.policy.runtime import Policy

        return Policy(self.data, self.cfg.runtime)


class Connection:
    """One connection: one episode at a time, its calibration and its action buffer."""

    def __init__(self, service: PolicyService):
        self.service = service
        self.policy = service.new_policy()
        self.started = False
        self.episodes = 0

    def handle(self, msg: dict[str, Any]) -> dict[str, Any]:
        """The reply to one request; bad requests get an "error" reply, never an exception."""
        try:
            if msg["type"] == W.RESET:
                return self.reset(msg)
            if msg["type"] == W.ACT:
                return self.act(msg)
            raise InputError(f"unknown message type {msg['type']!r} (expected {W.RESET!r} or {W.ACT!r})")
        except (InputError, KeyError, TypeError, ValueError) as e:
            what = f"missing field {e}" if isinstance(e, KeyError) else str(e)
            return {"type": W.ERROR, "error": what}

    def reset(self, msg: dict[str, Any]) -> dict[str, Any]:
        transform, calibration = None, None
        if msg.get("transform") is not None:
            transform = (np.asarray(msg["transform"]["R"], np.float64).reshape(3, 3),
                         np.asarray(msg["transform"]["d"], np.float64).reshape(3))
            calibration = {"R": transform[0], "d": transform[1], "fre_rms_mm": None, "fiducials": None}
        elif self.service.run_info["calibrated"]:
            fid = msg.get("fiducials")
            if fid is None:
                raise InputError("this run was trained on calibrated episodes: send the episode's "
                                 "fiducial touches (reset.fiducials) or its transform (reset.transform)")
            p = np.asarray(fid["p"], np.float64).reshape(-1, 3)
            touches = {int(i): p[k] for k, i in enumerate(np.asarray(fid["ids"]).ravel())}
            transform, calibration = episode_calibration(self.service.run_info, touches, msg.get("n_fiducials"),
                                                         f"episode {self.episodes + 1}")
        self.policy.reset(transform, episode_seed(msg.get("seed")))
        self.started = True
        self.episodes += 1
        return {"type": W.RESET, "calibration": calibration}

    def act(self, msg: dict[str, Any]) -> dict[str, Any]:
        if not self.started:
            raise InputError("send 'reset' (the episode's fiducial touches) before 'act'")
        t = float(msg["t"])
        qpos = np.asarray(msg["qpos"], np.float64)
        if qpos.shape != (self.policy.state_dim,):
            raise InputError(f"qpos must have shape {(self.policy.state_dim,)}, got {qpos.shape}")
        before = self.policy.last_query_t
        target = self.policy.act({"qpos": qpos, "images": dict(msg["images"])}, t)
        return {"type": W.ACTION, "t": t, "target": target, "queried": self.policy.last_query_t != before}


def episode_seed(seed: Any) -> Optional[list[int]]:
    """A reset's `seed` (an integer or a list of integers, or absent) as the policy takes it."""
    if seed is None:
        return None
    values = np.asarray(seed).ravel()
    if values.size == 0 or values.dtype.kind not in "iu":
        raise InputError(f"reset.seed must be an integer or a list of integers, got {seed!r}")
    return [int(v) for v in values]


def handler(service: PolicyService) -> Callable:
    """The websocket connection handler: hello, then one reply per request."""

    def serve_connection(ws) -> None:
        ws.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # small replies go out at once
        conn = Connection(service)
        ws.send(W.pack(service.hello))
        for data in ws:
            try:
                reply = conn.handle(W.unpack(data) if isinstance(data, bytes) else {"type": None})
            except Exception as e:  # noqa: BLE001 - undecodable bytes, or a bug: report it, keep serving
                log.debug("request failed", exc_info=True)
                reply = {"type": W.ERROR, "error": f"{type(e).__name__}: {e}"}
            ws.send(W.pack(reply))

    return serve_connection


def make_server(cfg: ServeConfig):
    """The websocket server of `cfg.run`, bound but not yet serving (call serve_forever)."""
    from websockets.sync.server import serve

    service = PolicyService(cfg)
    try:
        return serve(handler(service), cfg.host, cfg.port, max_size=None, compression=None)
    except OSError as e:
        raise InputError(f"cannot listen on {cfg.host}:{cfg.port} ({e.strerror or e})", field="--port") from None


def run(cfg: ServeConfig, ready: Optional[Callable[[str], None]] = None) -> None:
    """Serve until interrupted; `ready` receives the ws:// URL once the port is bound."""
    with make_server(cfg) as server:
        host, port = server.socket.getsockname()[:2]
        if ready is not None:
            ready(f"ws://{host}:{port}")
        server.serve_forever()
