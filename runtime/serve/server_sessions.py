"""Sessions of `bpg serve`: 128-bit tokens, the session table, and estimators sharing a model.

A session is one estimator state (window, tracking, body fit) named by a random 128-bit token
that the server issues in WELCOME. Only a connection that presents the token can resume the
session; a number (not secret, unique within the server) names it in logs and headers.

Every session's estimator is a PoseEstimator built around one template's onnxruntime
session (the model's weights and arena), so a session costs the estimator's own state, not
a model load (the weights' memory and the load time, once per session). The loop is
single-threaded, so the shared onnxruntime session is never run from two threads at once.
"""

from __future__ import annotations

import secrets
import threading
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from . import wire
from .quantiles import LatencyHistogram

if TYPE_CHECKING:
    from .server import Connection

FINISHED_KEPT = 64  # ended sessions remembered for the shutdown report
NO_TOKEN = bytes(wire.TOKEN_SIZE)


class Estimator(Protocol):
    """What the server needs of an estimator (bpg.runtime.estimator.PoseEstimator fits;
    ``fit_body`` and ``rest_offsets`` only for BODY requests)."""

    def step(self, timestamp: float, head: Any, left: Any, right: Any, *,
             valid: tuple[bool, bool, bool] = (True, True, True)) -> Any: ...

    def reset(self) -> None: ...


EstimatorFactory = Callable[[], Estimator]


def new_token(worker: int | None = None) -> bytes:
    """A fresh 128-bit session token (never all zero, which means "no token"). With several
    workers its first byte names the worker holding the session (120 random bits remain), so
    a resume reaching another worker can be handed to the right one."""
    while True:
        t = secrets.token_bytes(wire.TOKEN_SIZE)
        if worker is not None:
            t = bytes([worker]) + t[1:]
        if t != NO_TOKEN:
            return t


@dataclass
class Session:
    number: int
    token: bytes
    estimator: Estimator
    created: float
    last_frame: float  # monotonic time of the last accepted pose request (or creation)
    conn: Connection | None = None
    detached_at: float | None = None
    last_ts: float | None = None
    frames: int = 0
    rejects: int = 0
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    body: tuple[float, float] | None = None  # (height, arm span or 0) of the last BODY
    ended: str = ""


class SessionTable:
    """At most ``max_sessions`` sessions by token; ended ones kept briefly for the report."""

    def __init__(self, factory: EstimatorFactory, max_sessions: int, first_number: int = 1,
                 worker: int | None = None):
        if max_sessions < 1:
            raise ValueError("max_sessions must be >= 1")
        self.factory = factory
        self.max_sessions = max_sessions
        self._by_token: dict[bytes, Session] = {}
        self.finished: deque[Session] = deque(maxlen=FINISHED_KEPT)
        self._next_number = first_number
        self.worker = worker

    def __len__(self) -> int:
        return len(self._by_token)

    def __iter__(self) -> Iterator[Session]:
        return iter(list(self._by_token.values()))

    def get(self, token: bytes) -> Session | None:
        if token == NO_TOKEN:
            return None
        return self._by_token.get(bytes(token))

    def oldest_detached(self) -> Session | None:
        detached = [s for s in self._by_token.values() if s.conn is None]
        return min(detached, key=lambda s: s.detached_at or s.last_frame, default=None)

    def create(self, now: float) -> Session:
        """A new session; the caller checks the limit first. Raises what the factory raises."""
        est = self.factory()
        s = Session(self._next_number & 0xFFFFFFFF or 1, new_token(self.worker), est, now, now)
        self._next_number += 1
        self._by_token[s.token] = s
        return s

    def end(self, s: Session, why: str) -> None:
        if self._by_token.get(s.token) is s:
            del self._by_token[s.token]
            s.ended = why
            s.estimator = None  # type: ignore[assignment]  # its state is freed with it
            self.finished.append(s)


_PATCH_LOCK = threading.Lock()


def shared_model_factory(model: str | Path, threads: int = 1, convention: str = "bpg",
                         height_m: float | None = None,
                         arm_span_m: float | None = None) -> EstimatorFactory:
    """A factory of PoseEstimators that all share one loaded model.

    The template is built (and, with ``height_m``, fitted to that body) now, so a bad model
    or body fails at startup with its typed error. Each call builds a new PoseEstimator the
    ordinary way, except that its model load returns the template's onnxruntime session and
    metadata (the estimator's own buffers, bindings and state are its own), then gives it the
    template's rest skeleton.
    """
    from .. import estimator as est_mod
    from .. import inference

    template = est_mod.PoseEstimator(model, threads=threads, convention=convention)
    if height_m is not None:
        template.fit_body(height_m, arm_span_m)
    template.reset()
    shared, meta = template._session, template.metadata
    path = template.model_path
    fitted = not np.array_equal(template.rest_offsets, np.asarray(meta.rest_offsets))

    def make() -> Estimator:
        with _PATCH_LOCK:
            original = inference.load_session
            me = threading.get_ident()

            def load(p, *a, **kw):  # only this call, in this thread, gets the shared model
                if threading.get_ident() == me and Path(p) == path:
                    return shared, meta
                return original(p, *a, **kw)

            inference.load_session = load
            try:
                est = est_mod.PoseEstimator(path, threads=threads, convention=convention)
            finally:
                inference.load_session = original
        if fitted:
            est.set_rest_offsets(template.rest_offsets)
        return est

    make.template = template  # type: ignore[attr-defined]
    return make
