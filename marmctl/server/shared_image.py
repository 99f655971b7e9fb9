"""Shared memory between the server's link process and its realtime process.

Theory of operation
-------------------
Everything that crosses between the two processes every cycle goes through POSIX shared
memory (:mod:`multiprocessing.shared_memory`) as numpy structured records, never pickled:

* the **reference ring** (link → realtime): every reference message the link's session
  accepted, with its arrival time (the kernel's receive timestamp on the monotonic
  clock, which both processes share) and the session state it arrived in;
* the **link record** (link → realtime): the session state, the controller's session id
  and when it was last heard (client silence), whether the receive thread is handling a
  datagram, a heartbeat of the link process;
* the **telemetry ring** (realtime → link): each cycle's MOTOR/FT6/IMU/POWER records and
  the server-status figures; the link streams every record to a controller (the cycles
  since its last tick, oldest first) and the newest one to observers.

Each is a :class:`SeqlockRing`: one writer, any number of readers, ``slots`` records. A
slot carries a sequence lock (odd while the writer fills it) and the index of the record
it holds; a reader copies the record and accepts the copy only if the lock was even and
unchanged around the copy and the index is the one it asked for — a torn read is never
returned (it is retried, or reported as overrun when the writer lapped the reader). The
writer never waits for a reader. x86-64 keeps stores in program order (TSO), which is
what the lock needs; numpy's copies of the payload happen between the two lock stores.
A one-slot ring is a plain seqlock (the link record).

Layout of a ring's block: ``head`` (uint64, the index of the next record to write)
followed by ``slots`` of ``[("lock", u8), ("index", u8), ("payload", dtype)]``.
"""

from __future__ import annotations

import contextlib
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import numpy.typing as npt

from marmctl.protocol.messages import (
    FT6_DTYPE,
    IMU_DTYPE,
    MAX_MOTORS,
    MOTOR_REF_DTYPE,
    MOTOR_STATUS_DTYPE,
    POWER_DTYPE,
    as_bytes,
)

__all__ = [
    "FIGURES_DTYPE",
    "LINK_DTYPE",
    "MAX_SENSORS",
    "REF_DTYPE",
    "TELEMETRY_DTYPE",
    "Overrun",
    "SeqlockRing",
]

#: FT6, IMU and power boards at most per telemetry record (the wire's limit)
MAX_SENSORS = 16

#: one accepted reference message
REF_DTYPE: np.dtype[np.void] = np.dtype([
    ("arrival", "<f8"),  # monotonic time it arrived (kernel timestamp)
    ("state", "u1"),  # ServerState of the session when it arrived
    ("flags", "u1"),  # RefFlag
    ("count", "<u2"),  # records used
    ("records", MOTOR_REF_DTYPE, (MAX_MOTORS,)),
])

#: the link process's state, for the realtime process's decisions
LINK_DTYPE: np.dtype[np.void] = np.dtype([
    ("beat", "<f8"),  # monotonic time of the link's last sign of life
    ("state", "u1"),  # ServerState of the session
    ("controller", "u1"),  # 1: a controller is connected
    ("rx_busy", "u1"),  # 1: the receive thread holds datagrams not yet handled
    ("session_id", "<u4"),  # the controller's session id (0: none)
    ("last_rx", "<f8"),  # monotonic time the controller was last heard
    ("rx_busy_since", "<f8"),  # when rx_busy was set
    ("rx_drained_at", "<f8"),  # when the receive thread last found the socket empty
    ("trips_acked", "<u8"),  # robot-wide recoveries the session has applied
])

#: the realtime core's figures (StatusFigures and a few of its own)
FIGURES_DTYPE: np.dtype[np.void] = np.dtype([
    ("cycle", "<u8"), ("uptime_s", "<f8"), ("ref_period_mean_s", "<f8"),
    ("ref_window", "<u4"), ("refs_accepted", "<u8"), ("refs_refused", "<u8"),
    ("rate_violations", "<u8"), ("comm_breaks", "<u8"), ("overruns", "<u8"),
    ("cycle_jitter_p99_s", "<f8"), ("comm_gaps_absorbed", "<u8"),
    ("refs_jump_refused", "<u8"), ("period_s", "<f8"), ("ladder_armed", "u1"),
])

#: one cycle's telemetry (the records the four stream messages carry) and the figures
TELEMETRY_DTYPE: np.dtype[np.void] = np.dtype([
    ("cycle", "<u8"),
    ("time", "<f8"),  # monotonic time of the cycle's hook
    ("stream", "u1"),  # 1: the cycle's telemetry is for the session's receivers
    ("n_motors", "<u2"), ("n_ft6", "<u2"), ("n_imu", "<u2"), ("n_power", "<u2"),
    ("motors", MOTOR_STATUS_DTYPE, (MAX_MOTORS,)),
    ("ft6", FT6_DTYPE, (MAX_SENSORS,)),
    ("imu", IMU_DTYPE, (MAX_SENSORS,)),
    ("power", POWER_DTYPE, (MAX_SENSORS,)),
    ("figures", FIGURES_DTYPE),
])


class Overrun(Exception):
    """The writer lapped the reader: the records it asked for are gone."""

    def __init__(self, lost: int) -> None:
        super().__init__(f"{lost} records overwritten before they were read")
        self.lost = lost


class SeqlockRing:
    """A single-writer ring of numpy records in shared memory, a seqlock per slot.

    :param dtype: the record's structured dtype.
    :param slots: records kept (>= 1).
    :param name: attach to this existing block; None creates a new one (the creator
        unlinks it at :meth:`close`).
    """

    def __init__(self, dtype: np.dtype[Any], slots: int, name: str | None = None) -> None:
        if slots < 1:
            raise ValueError("slots must be >= 1")
        self.dtype = np.dtype(dtype)
        self.slots = slots
        self._slot_dtype = np.dtype([("lock", "<u8"), ("index", "<u8"),
                                     ("payload", self.dtype)])
        size = 8 + slots * self._slot_dtype.itemsize
        self._owner = name is None
        self._shm = shared_memory.SharedMemory(name=name, create=name is None, size=size)
        buf = self._shm.buf
        self._head: npt.NDArray[np.uint64] = np.ndarray((1,), np.uint64, buf, 0)
        self._ring: npt.NDArray[np.void] = np.ndarray((slots,), self._slot_dtype, buf, 8)
        self._lock: npt.NDArray[np.uint64] = self._ring["lock"]
        self._index: npt.NDArray[np.uint64] = self._ring["index"]
        self._payload: npt.NDArray[np.void] = self._ring["payload"]
        self._payload_bytes = as_bytes(self._payload)
        self._out_views: dict[int, tuple[npt.NDArray[np.void], npt.NDArray[np.void]]] = {}
        if self._owner:
            self._head[0] = 0
            self._lock[:] = 0
            self._index[:] = np.iinfo(np.uint64).max
        #: the writer's next index (a writer attached to an existing block resumes)
        self._next = int(self._head[0])
        #: the reader's next index (:meth:`read_new`)
        self.read_index = int(self._head[0])
        self._scratch = np.zeros((), self.dtype)
        #: records the writer overwrote before :meth:`read_new` saw them
        self.lost = 0

    @property
    def name(self) -> str:
        """The block's name (what another process attaches to)."""
        return self._shm.name

    @property
    def head(self) -> int:
        """The index of the next record the writer will write (records written)."""
        return int(self._head[0])

    # --- writer -------------------------------------------------------------------------

    def slot(self) -> npt.NDArray[np.void]:
        """The scratch record to fill before :meth:`commit` (reused by each commit)."""
        return self._scratch

    def commit(self, record: npt.NDArray[np.void] | None = None) -> int:
        """Publish ``record`` (default: the scratch record) as the next one.

        :return: its index.
        """
        i = self._next
        k = i % self.slots
        lock = self._lock
        lock[k] += 1  # odd: being written
        self._index[k] = i
        self._payload[k] = self._scratch if record is None else record
        lock[k] += 1  # even again: complete
        self._next = i + 1
        self._head[0] = i + 1
        return i

    # --- readers ------------------------------------------------------------------------

    def read(self, index: int, out: npt.NDArray[np.void] | None = None,
             retries: int = 1000) -> npt.NDArray[np.void] | None:
        """A consistent copy of record ``index`` (None: not written yet).

        :raises Overrun: the writer has overwritten it.
        """
        if index >= int(self._head[0]):
            return None
        k = index % self.slots
        lock, slot_index, payload = self._lock, self._index, self._payload_bytes
        target = None if out is None else self._bytes_of(out)
        raw = bytearray()
        for _ in range(retries):
            before = int(lock[k])
            if before & 1:
                continue  # the writer is in this slot now
            held = int(slot_index[k])
            if target is None:
                raw = bytearray(payload[k])
            else:
                target[...] = payload[k]
            if int(lock[k]) != before:
                continue  # torn: the writer came by during the copy
            if held != index:
                head = int(self._head[0])
                if held > index or head - index > self.slots:
                    raise Overrun(head - self.slots - index)
                return None  # pragma: no cover - published index not yet in the slot
            if out is None:
                return np.frombuffer(raw, self.dtype).reshape(())
            return out
        raise Overrun(1)  # the writer kept the slot busy: treat as lost

    def _bytes_of(self, out: npt.NDArray[np.void]) -> npt.NDArray[np.void]:
        """``as_bytes(out)``, kept for the few buffers a reader passes every cycle (a
        view costs more than the copy)."""
        cached = self._out_views.get(id(out))
        if cached is None or cached[0] is not out:
            if out.dtype != self.dtype or out.shape != ():
                raise ValueError(f"out must be a 0-d array of {self.dtype}")
            if len(self._out_views) >= 8:
                self._out_views.clear()
            cached = self._out_views[id(out)] = (out, as_bytes(out))
        return cached[1]

    def read_new(self) -> list[npt.NDArray[np.void]]:
        """The records written since this reader's last call, oldest first (records
        the writer overwrote meanwhile are skipped; :attr:`lost` counts them)."""
        head = int(self._head[0])
        out: list[npt.NDArray[np.void]] = []
        i = self.read_index
        if head - i > self.slots:
            self.lost += head - self.slots - i
            i = head - self.slots
        while i < head:
            try:
                record = self.read(i)
            except Overrun as exc:
                self.lost += max(exc.lost, 1)
                i = max(i + 1, int(self._head[0]) - self.slots + 1)
                continue
            if record is None:
                break
            out.append(record)
            i += 1
        self.read_index = i
        return out

    def latest(self, out: npt.NDArray[np.void] | None = None) -> npt.NDArray[np.void] | None:
        """A consistent copy of the newest record (None: nothing written yet)."""
        for _ in range(100):
            head = int(self._head[0])
            if head == 0:
                return None
            with contextlib.suppress(Overrun):
                record = self.read(head - 1, out)
                if record is not None:
                    return record
        return None

    def close(self) -> None:
        """Detach (and unlink the block if this ring created it). Idempotent."""
        shm, self._shm = self._shm, None  # type: ignore[assignment]
        if shm is None:
            return
        del self._head, self._ring, self._lock, self._index, self._payload
        del self._payload_bytes
        with contextlib.suppress(BufferError):
            shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                shm.unlink()
