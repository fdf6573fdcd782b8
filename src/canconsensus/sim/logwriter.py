"""Log files written by a process of their own, off the co-simulation's core.

The logger node of an in-process co-simulation hands every frame, in
batches over a pipe, to a writer process that owns the ``can.Logger``
writers (candump, ASC, BLF, our MCAP, ...). Encoding a frame for MCAP (JSON,
decoded signals, chunking in pure Python) costs about as much as simulating
it; on a second core it no longer adds to the run's wall time. The child
keeps writing whatever reaches it if the parent dies, and the MCAP writer
still flushes its chunks at least once a second.
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import multiprocessing as mp
import os
import queue
import signal
import threading
from collections.abc import Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, NamedTuple

import can

from canconsensus.errors import CanConsensusError

__all__ = ["LogWriterProcess", "check_distinct", "open_writers"]

#: Frames per message over the pipe (about a second of the paper's traffic): each message
#: wakes the pump thread, which then takes the GIL from the co-simulation to pickle it, and
#: on a busy machine the co-simulation waits until the OS runs that thread (with 64, py-spy
#: found it waiting there some 6% of a timed run on a loaded 2-core machine). A paced run
#: hands the writer every step anyway (LoggerNode).
BATCH = 1024


class Frame(NamedTuple):
    """One frame for the writer process (it reads each :data:`FrameFields` as one)."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    dlc: int
    data: bytes
    channel: str
    is_fd: bool
    bitrate_switch: bool
    error_state_indicator: bool


#: A :class:`Frame`'s fields as a plain tuple: what crosses the pipe. A NamedTuple
#: pickles through Python code, some ten times slower per frame, and the pump thread
#: that pickles the batches shares the co-simulation's interpreter.
FrameFields = tuple[float, int, bool, bool, bool, int, bytes, str, bool, bool, bool]


def open_writers(
    paths: Sequence[str | Path], scenario_toml: str, dbc_text: str | None, database: Any
) -> list[can.Listener]:
    """``can.Logger`` writers chosen by suffix; MCAP gets the scenario and DBC attached."""
    writers: list[can.Listener] = []
    try:
        for path in paths:
            extra: dict[str, Any] = {}
            if Path(path).suffix.lower() == ".mcap":
                attachments = {"scenario.toml": scenario_toml}
                if dbc_text is not None:
                    attachments["network.dbc"] = dbc_text
                extra = {"database": database, "attachments": attachments}
            writers.append(can.Logger(str(path), **extra))
    except BaseException:  # the ones already open are closed, then the error goes on
        for writer in writers:
            with contextlib.suppress(Exception):
                writer.stop()
        raise
    return writers


def _serve(conn: Connection, paths: list[str], scenario_toml: str, dbc_text: str | None,
           open_at_start: bool = False) -> None:
    """The writer process: frames and fault events in, log files out (opened at the first
    frames, or before it says it is ready with ``open_at_start``)."""
    # Ctrl-C reaches the whole process group. The parent decides what an interrupt
    # means and closes the pipe; the writer finishes writing what reached it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The parent joins this process after its ("done", ...): ending at the first exit
    # handler spares it the tear-down of cantools, mcap and numpy (a few tenths of a
    # second). Every file is closed and the answer sent by then.
    atexit.register(os._exit, 0)
    import cantools

    from canconsensus.plugins.mcap_log import McapWriter

    writers: list[can.Listener] = []
    # The files replace an earlier log of the same name only at the first frames: a logger
    # that gives up before a frame came (`node logger` with no bus traffic) leaves the
    # files it was given as they were. Opened at the start, the regular files are written
    # under a staging name (same folder and suffix) and renamed then; unused, they are
    # removed. Each (stage, target, the path given) of them; the others open then.
    stages: list[_Stage] = []
    at_first = list(paths)  # opened at the first frames (none left once they are)
    error: str | None = None
    try:
        database = (
            cantools.database.load_string(dbc_text, database_format="dbc") if dbc_text else None
        )
        if open_at_start:
            stages, at_first = _plan_stages(paths, os.getpid())
            try:
                writers = open_writers([st.stage for st in stages], scenario_toml, dbc_text,
                                       database)
            except OSError as exc:  # named by the path the user gave, not the staging name
                raise _named_as_given(exc, stages) from None
        conn.send(("ready", None))  # imports done (and the files open, if asked)
        while True:
            try:
                item = conn.recv()
            except EOFError:  # the parent is gone: keep what came
                break
            if item is None:
                break
            kind, payload = item
            if stages:  # open files keep being written under their new names
                _replace_targets(stages)
                stages = []
            if at_first:
                writers += open_writers(at_first, scenario_toml, dbc_text, database)
                at_first = []
            if kind == "frames":
                for frame in map(Frame._make, payload):
                    msg = can.Message(
                        timestamp=frame.timestamp, arbitration_id=frame.arbitration_id,
                        is_extended_id=frame.is_extended_id,
                        is_remote_frame=frame.is_remote_frame,
                        is_error_frame=frame.is_error_frame, dlc=frame.dlc, data=frame.data,
                        channel=frame.channel, is_rx=True, is_fd=frame.is_fd,
                        bitrate_switch=frame.bitrate_switch,
                        error_state_indicator=frame.error_state_indicator,
                    )
                    for writer in writers:
                        writer.on_message_received(msg)
            elif kind == "faults":
                channel, events = payload
                for writer in writers:
                    if isinstance(writer, McapWriter):
                        writer.write_events(channel, events)
    except Exception as exc:  # reported to the parent as one line
        error = f"{type(exc).__name__}: {exc}"
    finally:
        for writer in writers:
            try:
                writer.stop()
            except Exception as exc:
                error = error or f"{type(exc).__name__}: {exc}"
        for st in stages:  # opened at the start, and no frame came
            with contextlib.suppress(OSError):
                st.stage.unlink()
    with contextlib.suppress(BrokenPipeError, OSError):  # a parent that is gone
        conn.send(("done", error))


def check_distinct(paths: Sequence[str | Path]) -> None:
    """Two of ``paths`` that name one file (links followed) would write it twice over."""
    seen: dict[str, str | Path] = {}
    for path in paths:
        real = os.path.realpath(path)
        if real in seen:
            same = "" if str(seen[real]) == str(path) else f" (as {seen[real]})"
            raise CanConsensusError(f"{path}: the same log file given twice{same}")
        seen[real] = path


def _staging_name(path: Path, pid: int) -> Path:
    """Where writer process ``pid`` writes a log opened before its first frame until then:
    a hidden file beside ``path`` (a rename within the folder), ending as ``path`` does
    (python-can picks the writer by the suffixes)."""
    return path.with_name(f".{pid}-opening-{path.name}")


class _Stage(NamedTuple):
    """A log written under a staging name until the first frame, then renamed."""

    stage: Path  #: where it is written until then
    target: Path  #: what it replaces then: the path given, its links followed
    given: str  #: the path as given, for messages


def _plan_stages(paths: Sequence[str], pid: int) -> tuple[list[_Stage], list[str]]:
    """The logs to open under a staging name (a regular file, or none yet, at the path
    given, links followed: a symlinked log is written where it points, as when opened
    directly), and those to open at the first frame: anything else there (a FIFO, a
    device such as /dev/null) is opened as it is, never replaced."""
    stages: list[_Stage] = []
    at_first: list[str] = []
    for given in paths:
        target = Path(os.path.realpath(given))
        if target.exists() and not target.is_file():
            at_first.append(given)
        else:
            stages.append(_Stage(_staging_name(target, pid), target, given))
    return stages, at_first


def _named_as_given(exc: OSError, stages: Sequence[_Stage]) -> OSError:
    """An error about a staging name or a link's target (a rename's names both), named by
    the path the user gave instead; any other error as it is."""
    for st in stages:
        if exc.filename in (str(st.stage), str(st.target)):
            return type(exc)(exc.errno, exc.strerror, st.given)
    return exc


def _replace_targets(stages: Sequence[_Stage]) -> None:
    """Rename every staged log into place. What would stop a rename (a folder made at a
    target meanwhile) is checked for all of them first: an earlier log is replaced only if
    every one will be."""
    for st in stages:
        if st.target.is_dir():
            raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), st.given)
    for st in stages:
        try:
            os.replace(st.stage, st.target)
        except OSError as exc:
            raise _named_as_given(exc, stages) from None


class LogWriterProcess:
    """The parent's end: :meth:`add` frames, :meth:`faults`, then :meth:`close`.

    Batches go to the pipe from a thread of their own: a pipe holds some 64 KiB,
    and while the writer process starts (a fresh interpreter importing cantools
    and mcap, most of a second) or catches up, a blocking send would stall the
    co-simulation. The thread waits instead (a blocked write releases the GIL).
    """

    def __init__(
        self, paths: Sequence[Path], scenario_toml: str, dbc_text: str | None,
        *, open_at_start: bool = False,
    ) -> None:
        """``open_at_start``: the writer opens the files before it is ready (see
        :meth:`wait_ready`) rather than at the first frames."""
        check_distinct(paths)
        self._paths = [str(p) for p in paths]
        ctx = mp.get_context("spawn")  # no fork of a process that may hold threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve,
            args=(child, self._paths, scenario_toml, dbc_text, open_at_start),
            name="canconsensus-log-writer",
        )
        # The child ignores SIGINT from its first instruction: it inherits the ignored
        # disposition (and Python keeps it), so a Ctrl-C while it still imports cannot
        # kill it with a traceback of its own either. Only the main thread may set it.
        main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            self._proc.start()
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        child.close()
        self._batch: list[FrameFields] = []
        self._ready = False  # the writer's ("ready", None) has been read
        self._done: tuple[str | None] | None = None  # its ("done", error), if read first
        self._closed = False
        self._lost = False
        self._outbox: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._pump = threading.Thread(target=self._send_all, name="canconsensus-log-pipe",
                                      daemon=True)
        self._pump.start()

    def add(self, msg: can.Message, channel: str) -> None:
        self._batch.append((  # the fields of a Frame, in its order
            float(msg.timestamp), msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
            msg.is_error_frame, msg.dlc, bytes(msg.data), channel, msg.is_fd,
            msg.bitrate_switch, msg.error_state_indicator,
        ))
        if len(self._batch) >= BATCH:
            self.flush()

    def wait_ready(self, timeout: float = 300.0) -> None:
        """Wait until the writer process has started: imports done (it opens the files at
        the first frames, or by now with ``open_at_start``).

        A run paced by the wall clock waits for this before its first step: the writer's
        start-up takes most of a second of a core, which on a small machine it would
        otherwise take from the paced nodes. A writer that failed before it was ready
        (a log that cannot be opened) is reported here, before the run, as by
        :meth:`close`; a writer lost is reported by :meth:`close`.
        """
        if self._ready:
            return
        self._ready = True
        try:
            if not self._conn.poll(timeout):
                raise CanConsensusError(f"log writer did not start within {timeout:g} s")
            kind, error = self._conn.recv()
        except (EOFError, OSError):  # gone: close() says so
            return
        if kind == "done":  # it failed before it was ready
            self._done = (error,)
            if error is not None and not self._closed:
                self.close()  # raises: writing the logs failed

    def abort(self) -> None:
        """End the writer without waiting for it (a run that failed, or Ctrl-C, before or
        while it starts): it takes what it was sent and removes its unused staged files;
        one that does not end within a few seconds is killed, and its staged files are
        removed here."""
        if self._closed:
            return
        self._closed = True
        self._outbox.put(None)  # ends the pump, which ends the writer
        self._pump.join(2)
        self._conn.close()
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
            pid = self._proc.pid
            if pid is not None:
                for stage in _plan_stages(self._paths, pid)[0]:
                    with contextlib.suppress(OSError):
                        stage.stage.unlink()

    def _send_all(self) -> None:
        """The pump thread: everything queued, in order, to the pipe; None ends it."""
        while True:
            item = self._outbox.get()
            if not self._lost:
                try:
                    self._conn.send(item)
                except (BrokenPipeError, OSError):  # the writer failed; close() says why
                    self._lost = True
            if item is None:
                return

    def _send(self, item: Any) -> None:
        self._outbox.put(item)

    def flush(self) -> None:
        if self._batch:
            self._send(("frames", self._batch))
            self._batch = []

    def faults(self, events: list[dict[str, Any]], channel: str = "/faults") -> None:
        """Events for the MCAP log's ``/can`` + ``channel`` (faults, an attacker's frames)."""
        self.flush()
        self._send(("faults", (channel, events)))

    def close(self, timeout: float = 300.0) -> None:
        """Wait until every frame is written and the files are closed."""
        if self._closed:
            return
        self._closed = True
        error: str | None = None
        try:
            self.flush()
            self._send(None)
            self._pump.join(timeout)
            if self._pump.is_alive():
                raise CanConsensusError(f"log writer did not take the frames within {timeout:g} s")
            self.wait_ready(timeout)
            if self._done is not None:
                (error,) = self._done
            else:
                if not self._conn.poll(timeout):
                    raise CanConsensusError(f"log writer did not finish within {timeout:g} s")
                _, error = self._conn.recv()
        except (BrokenPipeError, EOFError, OSError) as exc:
            error = f"log writer process lost: {exc}"
        finally:
            self._conn.close()
            self._proc.join(10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()
        if error is not None:
            raise CanConsensusError(f"writing the logs failed: {error}")
