"""The policy server's wire protocol and its Python client (`rcmact serve`, docs/formats.md).

Messages are msgpack maps over a websocket, one request, one reply, each with a "type".
numpy arrays travel as {"__ndarray__": True, "dtype", "shape", "data": raw bytes}, the
convention openpi's msgpack-numpy uses. On connecting, the server sends "hello" (what the
policy expects); then the client sends "reset" at each episode start (its fiducial touches:
the server solves the episode's calibration; its seed, if any, seeds a sampled latent) and
"act" at its control rate (time, proprio, stereo frames), and gets back the target for that
time. A bad request is answered with
{"type": "error", "error": text} and the connection stays open.

    with PolicyClient("ws://laptop:8765") as policy:
        policy.reset(fiducials={1: p1, 2: p2, 3: p3})      # robot-frame touches, mm
        target = policy.act({"qpos": q, "images": {"left": L, "right": R}}, t_s)
"""

from __future__ import annotations

import socket
from typing import Any, Mapping, Sequence

import msgpack
import numpy as np

from rcmact_cli.core.errors import InputError

PROTOCOL = 1
HELLO, RESET, ACT, ACTION, ERROR = "hello", "reset", "act", "action", "error"
NDARRAY = "__ndarray__"


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {NDARRAY: True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _decode(obj: dict) -> Any:
    if obj.get(NDARRAY) is True:
        return np.frombuffer(obj["data"], dtype=np.dtype(obj["dtype"])).reshape(obj["shape"])
    return obj


def pack(message: Mapping[str, Any]) -> bytes:
    """A message as msgpack bytes, numpy arrays included."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> dict[str, Any]:
    """msgpack bytes back into a message; arrays come back read-only."""
    msg = msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    if not isinstance(msg, dict) or "type" not in msg:
        raise ValueError("a message is a map with a 'type'")
    return msg


class PolicyClient:
    """A policy served by `rcmact serve`, with `Policy`'s episode interface (reset, act)."""

    def __init__(self, url: str, timeout_s: float = 30.0):
        import contextlib

        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()
        try:
            self._ws = self._stack.enter_context(connect(url, open_timeout=timeout_s, max_size=None,
                                                         compression=None))
        except (OSError, TimeoutError) as e:
            raise InputError(f"cannot reach the policy server ({e})", field="--server") from None
        except Exception as e:  # noqa: BLE001 - websockets' handshake errors: a bad URL or not a server
            raise InputError(f"not a policy server at {url} ({type(e).__name__}: {e})",
                             field="--server") from None
        self._ws.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.timeout_s = timeout_s
        self.hello = self._receive()
        if self.hello.get("type") != HELLO or self.hello.get("protocol") != PROTOCOL:
            raise InputError(f"the server speaks {self.hello.get('type')!r} protocol "
                             f"{self.hello.get('protocol')!r}, this client {PROTOCOL}", field="--server")

    def _receive(self) -> dict[str, Any]:
        return unpack(self._ws.recv(timeout=self.timeout_s))

    def request(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """Send one message; its reply (an "error" reply raises InputError)."""
        self._ws.send(pack(message))
        reply = self._receive()
        if reply["type"] == ERROR:
            raise InputError(f"policy server: {reply['error']}", field="--server")
        return reply

    def reset(self, fiducials: Mapping[int, np.ndarray] | None = None, n_fiducials: int | None = None,
              transform: tuple[np.ndarray, np.ndarray] | None = None,
              seed: int | Sequence[int] | None = None) -> dict[str, Any] | None:
        """Start an episode: the server solves (R, d) from the robot-frame fiducial touches
        {id: (3,) mm} against the run's C0 reference (or takes `transform` as given); `seed` seeds
        the episode's latent draws (`Policy.reset`); returns the calibration it will use (None for
        a run trained without calibration)."""
        msg: dict[str, Any] = {"type": RESET, "n_fiducials": n_fiducials}
        if seed is not None:
            msg["seed"] = np.atleast_1d(np.asarray(seed, np.int64))
        if fiducials is not None:
            ids = sorted(fiducials)
            msg["fiducials"] = {"ids": np.asarray(ids, np.int64),
                                "p": np.stack([np.asarray(fiducials[i], np.float64) for i in ids])}
        if transform is not None:
            msg["transform"] = {"R": np.asarray(transform[0], np.float64),
                                "d": np.asarray(transform[1], np.float64)}
        return self.request(msg)["calibration"]

    def act(self, observation: Mapping[str, Any], t_s: float) -> np.ndarray:
        """The target (5,) in the robot frame for time t_s (s since the episode's start)."""
        reply = self.request({"type": ACT, "t": float(t_s),
                              "qpos": np.asarray(observation["qpos"], np.float64),
                              "images": {c: np.asarray(im) for c, im in observation["images"].items()}})
        return np.array(reply["target"], dtype=np.float64)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
