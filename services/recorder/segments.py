"""The recorder's files: opening the recording (`open_recording`: the .rrd file sink, and the
gRPC server sink of the live view), the default blueprint of every file (`BlueprintSource`), and
the rotation of segment files (`Segments`).

Segments (`segment_s` > 0, `--segment-s`; the graph uses 10 s; not with the live view): every
segment_s the buffered series are sent, the open file is renamed <stem>.part<k><suffix>
(k = 1, 2, ...) and the stream saved to a fresh file at `path`, which closes the renamed one
with its footer. So a kill -9 loses at most the open segment (the one at `path`), and every
closed part passes `rerun rrd verify`. The parts are one recording (same recording id):
`rerun run.part*.rrd run.rrd` opens them together; the map and static styles are in the first.
Every part carries the default blueprint, from one blueprint stream per recorder (BlueprintSource:
`rec.save(..., default_blueprint=...)` per segment leaked a rerun stream each time, ~6 MB/min).
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

from services.recorder.entities import Recorder, default_blueprint
from services.recorder.web_viewer import LOOPBACK
from shared.osutil import free_port

log = logging.getLogger("splatpilot.recorder")


class BlueprintSource:
    """The default blueprint as a fresh in-memory storage for every file sink, from ONE blueprint
    stream per recorder.

    `rec.save(path, default_blueprint=...)` makes a new blueprint RecordingStream on every call,
    and rerun 0.41 never frees it: two threads and ~0.9 MB stay behind per call. With a segment
    every 10 s that was the recorder's steady ~6 MB/min growth in the chaos soak. Here the one
    stream gets a new memory sink, the blueprint is logged into it, and its storage is handed to
    the file sink (`rerun_bindings.save`, what `rec.save` calls). Without those (private) entry
    points only the first file gets the blueprint (`storage()` is then None after the first)."""

    def __init__(self, application_id: str) -> None:
        import rerun as rr

        self.application_id = application_id
        self.blueprint = default_blueprint()
        self._stream = None
        self._bindings = None
        self._fallback_used = False
        try:
            from rerun import bindings
            from rerun.recording_stream import RecordingStream

            self._stream = RecordingStream._from_native(bindings.new_blueprint(
                application_id=application_id, make_default=False, make_thread_default=False, default_enabled=True))
            self._bindings = bindings
        except Exception:  # another rerun version: fall back on the public API
            log.warning("recorder: rerun %s: no reusable blueprint stream; later segments carry no blueprint",
                        getattr(rr, "__version__", "?"))

    def save(self, rec, path: Path) -> None:
        """Point `rec`'s file sink at `path` (a new file), with the blueprint when possible."""
        if self._stream is None or self._bindings is None:
            if self._fallback_used:
                rec.save(str(path))
            else:
                rec.save(str(path), default_blueprint=self.blueprint)
                self._fallback_used = True
            return
        mem = self._stream.memory_recording()  # a new sink: it gets what is logged from now on
        self._stream.set_time("blueprint", sequence=0)
        self.blueprint._log_to_stream(self._stream)
        self._stream.flush()
        self._bindings.save(path=str(path), default_blueprint=mem.storage, recording=rec.to_native(),
                            write_footer=True)


def open_recording(path: Path, application_id: str = "splatpilot", grpc_port: int | None = None,
                   memory_limit: str = "1GiB", blueprints: BlueprintSource | None = None):
    """A RecordingStream saving to `path` with the default blueprint (an existing file at
    `path` is renamed to <stem>.<k><suffix> first, k = 1, 2, ...; `blueprints`: the
    blueprint source to use, see BlueprintSource).

    With `grpc_port` (0: a free one) it also serves the stream over gRPC on 127.0.0.1:
    returns (rec, grpc url or None)."""
    import rerun as rr

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():  # a restarted recorder keeps what its predecessor wrote
        k = 1
        while (kept := path.with_name(f"{path.stem}.{k}{path.suffix}")).exists():
            k += 1
        path.rename(kept)
        log.warning("recorder: %s existed; kept it as %s", path, kept.name)
    rec = rr.RecordingStream(application_id)
    if grpc_port is None:
        if blueprints is None:
            rec.save(str(path), default_blueprint=default_blueprint())
        else:
            blueprints.save(rec, path)
        return rec, None
    sink = rr.GrpcServerSink(bind_ip=LOOPBACK, port=grpc_port or free_port(LOOPBACK), server_memory_limit=memory_limit)
    rec.set_sinks(rr.FileSink(str(path)), sink, default_blueprint=default_blueprint())
    return rec, sink.uri


class Segments:
    """Rotates the file sink of `rec` every `segment_s` (see the module docstring)."""

    def __init__(self, rec, path: Path, segment_s: float, blueprints: BlueprintSource | None = None) -> None:
        self.rec, self.path, self.segment_s = rec, path, segment_s
        if blueprints is None:
            from rerun.recording_stream import get_application_id

            blueprints = BlueprintSource(get_application_id(recording=rec) or "splatpilot")
        self.blueprints = blueprints
        self.started = time.monotonic()
        self.k = 0
        while self.part(self.k + 1).exists():  # a restarted recorder goes on numbering
            self.k += 1

    def part(self, k: int) -> Path:
        return self.path.with_name(f"{self.path.stem}.part{k:04d}{self.path.suffix}")

    def maybe_rotate(self, writer: Recorder) -> Path | None:
        if self.segment_s <= 0 or time.monotonic() - self.started < self.segment_s:
            return None
        self.started = time.monotonic()
        writer.maybe_flush(force=True)
        self.k += 1
        closed = self.part(self.k)
        os.replace(self.path, closed)  # the sink keeps writing to the renamed file until replaced
        self.blueprints.save(self.rec, self.path)  # closes it (footer)
        writer.restyle()
        log.info("recorder: closed segment %s", closed.name)
        return closed
