"""TensorBoard event files of a run: ``<run>/tb/seed_<seed>/events.out.tfevents.*``.

Written by the host side (:func:`rmjax.train.runner.run_to_dir`, the host-task loop) from
the rows it already has after every chunk: the metric rows (``metrics.csv``, tags
``metrics/<column>``) and the learner's diagnostics (``learner.csv``, tags
``learner/<column>``), at step = environment steps per seed. NaN values (no evaluation, no
update yet) are left out. The writer is tensorboardX's synchronous ``EventsWriter`` (no
TensorFlow, no writer thread per seed); TensorBoard itself is not a dependency.

Resume: the first chunk a process writes rewrites the run's whole history so far (from the
rows restored with the checkpoint), in a new event file that starts with a purge at the first
step, so TensorBoard drops what earlier files of the same seed said from that step on: no
point is shown twice and none is lost, even if an earlier process died between its checkpoint
and its event write. Event files are never deleted (each session of a resumed run adds one).
"""

from __future__ import annotations

import itertools
import math
import os
import pathlib
import time

TB_DIR = "tb"
SKIPPED_COLUMNS = ("seed", "step", "wall_time_s")
_session = itertools.count()


def seed_dir(run_dir: str | os.PathLike, seed: int) -> pathlib.Path:
    return pathlib.Path(run_dir) / TB_DIR / f"seed_{seed}"


def _scalars(row: dict, prefix: str) -> list[tuple[str, float]]:
    out = []
    for k, v in row.items():
        if k in SKIPPED_COLUMNS or isinstance(v, str) or v is None:
            continue
        try:
            value = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(value):
            out.append((f"{prefix}/{k}", value))
    return out


class TensorBoardLog:
    """One run's event files, one directory per seed (see the module doc)."""

    def __init__(self, run_dir: str | os.PathLike):
        self.run_dir = pathlib.Path(run_dir)
        self._writers: dict = {}
        self._started = False

    def on_chunk(self, info: dict) -> None:
        """Write a chunk's rows (``info`` as ``progress_fn`` gets it); the whole history on
        the first call of this process."""
        if self._started:
            rows, learner = info["rows"], info.get("learner_rows", [])
        else:
            rows, learner = info["rows_so_far"], info.get("learner_rows_so_far", [])
        by_seed: dict[int, dict[int, list]] = {}
        for prefix, table in (("metrics", rows), ("learner", learner)):
            for row in table:
                points = by_seed.setdefault(int(row["seed"]), {})
                points.setdefault(int(row["step"]), []).extend(_scalars(row, prefix))
        for seed, points in sorted(by_seed.items()):
            writer = self._writer(seed, min(points) if not self._started else None)
            for step in sorted(points):
                writer.write_event(_event(step, points[step]))
            writer.flush()
        self._started = True

    def _writer(self, seed: int, purge_step: int | None):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        writer = self._writers.get(seed)
        if writer is None:
            directory = seed_dir(self.run_dir, seed)
            earlier = directory.is_dir() and any(directory.glob("events.out.tfevents.*"))
            directory.mkdir(parents=True, exist_ok=True)
            # tensorboardX names files by the second: a suffix that keeps names unique and
            # in time order (TensorBoard reads a run's files in name order).
            writer = EventsWriter(str(directory / "events"),
                                  f".{time.time_ns():020d}.{os.getpid()}.{next(_session)}")
            if earlier and purge_step is not None:
                writer.write_event(Event(wall_time=time.time(), step=purge_step,
                                         session_log=SessionLog(status=SessionLog.START)))
            self._writers[seed] = writer
        return writer

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()


def _event(step: int, scalars: list[tuple[str, float]]):
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.proto.summary_pb2 import Summary

    return Event(wall_time=time.time(), step=step,
                 summary=Summary(value=[Summary.Value(tag=t, simple_value=v)
                                        for t, v in scalars]))


def read_events(path: str | os.PathLike):
    """The ``Event`` protos of one event file, in order (TFRecord framing: length, its CRC,
    the Event bytes, their CRC; the CRCs are not checked)."""
    import struct

    from tensorboardX.proto.event_pb2 import Event

    data = pathlib.Path(path).read_bytes()
    pos = 0
    while pos + 12 <= len(data):
        (length,) = struct.unpack("<Q", data[pos:pos + 8])
        yield Event.FromString(data[pos + 12:pos + 12 + length])
        pos += 12 + length + 4


def read_scalars(directory: str | os.PathLike) -> dict[str, list[tuple[int, float]]]:
    """``tag -> [(step, value), ...]`` of one seed's directory as TensorBoard shows it: the
    files in name order, a purge (``SessionLog.START``) dropping the points at or after its
    step read so far. For tests and quick looks without TensorBoard."""
    from tensorboardX.proto.event_pb2 import SessionLog

    out: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(pathlib.Path(directory).glob("events.out.tfevents.*")):
        for event in read_events(path):
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                out = {t: [(s, v) for s, v in pts if s < event.step] for t, pts in out.items()}
            for value in event.summary.value:
                out.setdefault(value.tag, []).append((int(event.step),
                                                      float(value.simple_value)))
    return out
