"""Live viewers beside the .rrd file: the `SinkFactory` a `RunRecorder` calls, spawning a local
viewer or connecting to a running one (`viewer_sinks`), and finding the `rerun` executable."""

from __future__ import annotations

import logging
import socket
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import rerun as rr
from rerun.sinks import LogSinkLike

_log = logging.getLogger(__name__)

SinkFactory = Callable[[rr.RecordingStream], Sequence[LogSinkLike]]
"""Called once with the recording when the recorder opens; returns the extra sinks (besides
the .rrd file)."""


def check_viewer_url(url: str) -> str:
    """`url` if rerun accepts it as a viewer's gRPC address (rerun+http://HOST:PORT/proxy);
    ValueError naming the problem otherwise."""
    try:
        rr.GrpcSink(url)  # parses the address; connects only once it is a recording's sink
    except RuntimeError as exc:
        raise ValueError(f"--connect {url!r}: {exc}") from None
    return url


def rerun_executable() -> str | None:
    """The `rerun` beside the running interpreter (a venv's bin/ is often not on PATH)."""
    candidate = Path(sys.executable).parent / "rerun"
    return str(candidate) if candidate.is_file() else None


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def viewer_sinks(
    *, spawn: bool = False, connect_url: str | None = None, port: int = 9876
) -> SinkFactory:
    """Extra sinks for a live viewer: `spawn` starts a local viewer (left open for the user when
    the run ends) unless one already listens on `port`; `connect_url` streams to a running one
    (e.g. "rerun+http://127.0.0.1:9876/proxy")."""

    def factory(rec: rr.RecordingStream) -> list[LogSinkLike]:
        url = connect_url
        if spawn and url is None:
            rr.spawn(port=port, connect=False, recording=rec, executable_path=rerun_executable())
            if not _listening(port):
                # e.g. no display: an unreachable sink would only hold up the end of the run
                _log.warning("recorder: the rerun viewer did not start; recording to file only")
                return []
            url = f"rerun+http://127.0.0.1:{port}/proxy"
        return [rr.GrpcSink(url)] if url is not None else []

    return factory
