"""``LocalBus``: the python-can interface ``marmlocal``, an in-process bus for lockstep.

Usage::

    emulator_bus = can.Bus(interface="marmlocal", channel="lockstep-1", fd=True)
    master_bus = can.Bus(interface="marmlocal", channel="lockstep-1", fd=True)

It has the semantics of python-can's ``virtual`` interface (every bus on a channel
receives what the others send, ``receive_own_messages`` optional, software filters,
``recv`` with a timeout) at a lower cost per frame, which is what the in-process
lockstep simulation spends most of its bus time on:

* a receiver gets a fresh :class:`can.Message` built from the fields (``virtual`` deep-
  copies each frame for each receiver: ~3x the cost);
* ``send_batch`` delivers a whole cycle's frames with one lock and one wake-up per
  receiver (the master's SYNC + RPDOs, the emulator's TPDOs), so a receiver does not
  wake up once per frame while the sender still holds the GIL; ``recv_batch`` takes
  everything queued under one lock (the master's cyclic receive).

* ``attach_receiver(handler)`` makes a bus deliver by calling ``handler(msg)`` in the
  sender's thread instead of queueing (what the lockstep emulator does: no thread hop at
  all, a SYNC returns once the emulator has answered it).

Queues are unbounded by default, as ``virtual``'s: a lockstep simulation must never
lose a frame. With ``rx_queue_size`` the oldest frames are dropped (and counted in
:attr:`LocalBus.dropped`) when a receiver falls behind.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import can
from can.bus import CanProtocol

__all__ = ["LocalBus"]

_channels: dict[str, list[LocalBus]] = {}
#: python-can's bus logger (BusABC.recv logs every received frame there)
_BUS_LOG = logging.getLogger("can.bus")
_channels_lock = threading.Lock()


class LocalBus(can.BusABC):
    """One participant of an in-process channel (see the module docstring).

    :param channel: the channel name; buses with the same name in one process share it.
    :param receive_own_messages: also receive what this bus sends.
    :param fd: CAN FD frames allowed (a FD frame on a bus opened without it is refused).
    :param preserve_timestamps: keep the sender's timestamps instead of the send time.
    :param rx_queue_size: bound of the receive queue (0: unbounded).
    """

    def __init__(self, channel: Any = "marmlocal", receive_own_messages: bool = False,
                 fd: bool = True, preserve_timestamps: bool = False, rx_queue_size: int = 0,
                 **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=receive_own_messages,
                         fd=fd, **kwargs)
        if rx_queue_size < 0:
            raise ValueError(f"rx_queue_size must be >= 0, not {rx_queue_size}")
        self.channel_id = str(channel)
        self.channel_info = f"marmlocal channel {self.channel_id!r}"
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = fd
        self._receive_own = receive_own_messages
        self._preserve_timestamps = preserve_timestamps
        self._queue: collections.deque[can.Message] = collections.deque(
            maxlen=rx_queue_size or None)
        self._cond = threading.Condition(threading.Lock())
        self._open = True
        self._handler: Callable[[can.Message], None] | None = None
        #: frames dropped because the receive queue was full (``rx_queue_size``)
        self.dropped = 0
        with _channels_lock:
            self._peers = _channels.setdefault(self.channel_id, [])
            self._peers.append(self)

    # --- receiving ----------------------------------------------------------------------

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """As :meth:`can.BusABC.recv`; a frame already queued on a bus without filters
        is returned at once (the lockstep master takes a cycle's 23 TPDOs so: python-
        can's loop, clock reads and the condition's lock were half of each one's cost)."""
        queue = self._queue
        if queue and self._filters is None and self._open:
            try:
                msg = queue.popleft()  # the one consumer; senders only append
            except IndexError:
                pass
            else:
                if _BUS_LOG.isEnabledFor(self.RECV_LOGGING_LEVEL):
                    _BUS_LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
                return msg
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        queue = self._queue
        with self._cond:
            if not queue:
                if timeout is None:
                    while not queue and self._open:
                        self._cond.wait()
                elif timeout > 0:
                    deadline = time.monotonic() + timeout
                    while not queue and self._open:
                        remaining = deadline - time.monotonic()
                        if remaining <= 0:
                            break
                        self._cond.wait(remaining)
            if queue:
                return queue.popleft(), False
        return None, False

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """Every frame queued for this bus, waiting up to ``timeout`` (None: forever) for
        the first; an empty list when none came. Not part of python-can's API: the fast
        path of a cyclic receiver (one lock per batch, as :meth:`send_batch`).

        :raises can.CanOperationError: the bus is shut down.
        """
        first, _ = self._recv_internal(timeout)
        if first is None:
            return []
        queue = self._queue
        with self._cond:
            frames = [first, *queue]
            queue.clear()
        if self._filters is not None:
            frames = [f for f in frames if self._matches_filters(f)]
        return frames

    def attach_receiver(self, handler: Callable[[can.Message], None] | None) -> None:
        """Deliver this bus's frames by calling ``handler(msg)`` in the sender's thread
        (after the filters) instead of queueing them for :meth:`recv`; ``None`` goes back
        to the queue. The handler must not block: the sender waits for it. It gets the
        sender's own frame, not a copy (the copies were a third of the lockstep bus's
        cost): it must neither keep nor modify it, and its timestamp, channel and
        ``is_rx`` are the sender's."""
        self._check_open()
        self._handler = handler

    def _deliver(self, frames: list[can.Message]) -> None:
        handler = self._handler
        if handler is not None:
            if self._filters is None:  # (what _matches_filters would say: one call less)
                for frame in frames:
                    handler(frame)
                return
            for frame in frames:
                if self._matches_filters(frame):
                    handler(frame)
            return
        queue = self._queue
        with self._cond:
            if queue.maxlen is not None:
                overflow = len(queue) + len(frames) - queue.maxlen
                if overflow > 0:
                    self.dropped += overflow
            queue.extend(frames)
            self._cond.notify()

    # --- sending ------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to every other bus of the channel (and to this one when it
        receives its own messages).

        :raises can.CanOperationError: the bus is shut down, or a FD frame on a bus
            opened without ``fd``.
        """
        self.send_batch((msg,), timeout)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Deliver several frames at once: one lock and one wake-up per receiver.

        Not part of python-can's API; the fast path for a cyclic sender.

        :raises can.CanOperationError: as :meth:`send`; nothing is sent then.
        """
        self._check_open()
        if not msgs:
            return
        if not self._fd:
            for msg in msgs:
                if msg.is_fd:
                    raise can.CanOperationError(
                        f"id 0x{msg.arbitration_id:X}: CAN FD frame on a marmlocal bus "
                        "opened without fd=True")
        stamp = None if self._preserve_timestamps else time.time()
        for peer in tuple(self._peers):
            if peer is self and not self._receive_own:
                continue
            if peer._handler is not None:  # handled before this returns: no copy needed
                peer._deliver(list(msgs))
                continue
            is_rx = peer is not self
            peer._deliver([_copy(msg, stamp, self.channel_id, is_rx) for msg in msgs])

    # --- lifecycle ----------------------------------------------------------------------

    def _check_open(self) -> None:
        if not self._open:
            raise can.CanOperationError("marmlocal bus is shut down")

    def shutdown(self) -> None:
        super().shutdown()
        if not self._open:
            return
        self._open = False
        with _channels_lock:
            peers = _channels.get(self.channel_id)
            if peers is not None:
                if self in peers:
                    peers.remove(self)
                if not peers:
                    del _channels[self.channel_id]
        with self._cond:
            self._cond.notify_all()

    @staticmethod
    def _detect_available_configs() -> list[Any]:
        return []


_Message = can.Message
_new_message = can.Message.__new__


def _copy(msg: can.Message, stamp: float | None, channel: str, is_rx: bool) -> can.Message:
    """A receiver's own frame (the data is copied): what ``can.Message(...)`` with every
    field of ``msg`` builds, its slots set directly (a quarter of the constructor's cost,
    ~0.25 against ~1 µs a frame; ``copy.deepcopy``, what ``virtual`` does: ~4 µs)."""
    copy = _new_message(_Message)
    copy.timestamp = msg.timestamp if stamp is None else stamp
    copy.arbitration_id = msg.arbitration_id
    copy.is_extended_id = msg.is_extended_id
    copy.is_remote_frame = remote = msg.is_remote_frame
    copy.is_error_frame = msg.is_error_frame
    copy.channel = channel
    copy.dlc = msg.dlc
    copy.data = bytearray() if remote else bytearray(msg.data)
    copy.is_fd = msg.is_fd
    copy.is_rx = is_rx
    copy.bitrate_switch = msg.bitrate_switch
    copy.error_state_indicator = msg.error_state_indicator
    return copy
