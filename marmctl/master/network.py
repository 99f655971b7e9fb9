"""The master's CANopen network on a caller-provided python-can bus.

Theory of operation
-------------------
:class:`MasterNetwork` is a :class:`canopen.Network` that never opens a bus of its own
and never starts canopen's ``can.Notifier``. One receiver thread (:meth:`start`) owns
``bus.recv``; each frame goes either to a *fast handler* registered for its CAN id (the
cyclic path's TPDO slots: one dict lookup, no canopen code) or to canopen's subscriber
table (:meth:`canopen.Network.notify`: SDO responses, heartbeats, EMCY, ...). *Taps*
(:meth:`add_tap`) see every frame received (discovery's boot-up listener, recorders);
*send taps* (:meth:`add_tx_tap`) every frame sent (the CAN trace). A tap added with
``batch=True`` gets the frames of a batch in one call (the flight recorder: one lock per
batch). :meth:`dispatch_batch` is :meth:`dispatch` for the frames a bus's ``recv_batch``
returns at once (the cyclic loop's receive).

:meth:`send_message` (which canopen's SDO/NMT/SYNC code calls) is overridden for CAN FD:
with ``fd=True`` every frame is sent with ``is_fd``/``bitrate_switch`` set and its data
padded with zeros to a valid CAN FD length — canopen builds classic frames, which
python-can rejects beyond 8 bytes. Sends always carry a timeout (a ``virtual`` bus
``send()`` without one can block forever on a full queue). :meth:`send_batch` uses the
bus's ``send_batch`` when it has one (one syscall for many frames), else ``send`` in a
loop.

:func:`open_bus` creates the python-can bus a :class:`~marmctl.config.BusConfig`
describes; nothing here knows which kind of bus it is.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import can
import canopen

from marmctl.config import BusConfig
from marmctl.errors import MasterError
from marmctl.master.pdo import fd_length
from marmctl.scheduling import os_named

__all__ = ["FrameHandler", "MasterNetwork", "open_bus"]

LOG = logging.getLogger(__name__)

#: A fast handler / tap: called in the receiver thread with the received message.
FrameHandler = Callable[[can.Message], None]
BatchHandler = Callable[[Sequence[can.Message]], None]

_RECV_POLL_S = 0.05


def open_bus(bus_config: BusConfig, **overrides: Any) -> can.BusABC:
    """Create the python-can bus described by the configuration.

    ``interface``, ``channel`` and ``fd`` come from the config; ``overrides`` (e.g.
    ``bitrate``, ``data_bitrate``, ``channel``) are passed to :class:`can.Bus` as is.

    :raises MasterError: python-can cannot open the bus (the message names interface and
        channel).
    """
    kwargs: dict[str, Any] = {
        "interface": bus_config.interface,
        "channel": bus_config.channel,
        "fd": bus_config.fd,
    }
    kwargs.update(overrides)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, ValueError, OSError, ImportError) as exc:
        raise MasterError(
            f"cannot open the fieldbus (interface {kwargs['interface']!r}, channel "
            f"{kwargs['channel']!r}): {exc}"
        ) from exc


class MasterNetwork(canopen.Network):
    """A canopen :class:`~canopen.Network` on an existing bus, with FD-aware sends and
    one receiver thread that dispatches to fast handlers, taps and canopen.

    :param bus: the python-can bus (owned by the caller; :meth:`disconnect` does not
        shut it down).
    :param fd: send CAN FD frames (``is_fd``, ``bitrate_switch``, FD length padding).
    :param send_timeout_s: the timeout of every ``bus.send``.
    """

    def __init__(self, bus: can.BusABC, fd: bool = True, send_timeout_s: float = 0.05) -> None:
        super().__init__(bus)
        self.fd = fd
        self.bitrate_switch = fd
        self.send_timeout_s = send_timeout_s
        self.fast_handlers: dict[int, FrameHandler] = {}
        self._taps: list[FrameHandler] = []
        self._tx_taps: list[FrameHandler] = []
        self._batch_taps: list[BatchHandler] = []
        self._tx_batch_taps: list[BatchHandler] = []
        self._rx_thread: threading.Thread | None = None
        self._running = threading.Event()
        self._pause_request = threading.Event()
        self._parked = threading.Event()
        self._resume = threading.Event()
        self._batch: Callable[..., None] | None = getattr(bus, "send_batch", None)
        #: Exceptions raised by handlers (counted, first one logged).
        self.handler_errors = 0
        #: Frames received by the receiver thread.
        self.frames_received = 0
        self._awaiting = 0
        self._awaiting_lock = threading.Lock()

    # --- receiving ------------------------------------------------------------------

    def connect(self, *args: Any, **kwargs: Any) -> MasterNetwork:
        """Start the receiver thread (the bus already exists; nothing is opened)."""
        self.start()
        return self

    def start(self) -> None:
        """Start the receiver thread (idempotent)."""
        if self._rx_thread is not None and self._rx_thread.is_alive():
            return
        self._running.set()
        self._rx_thread = threading.Thread(target=os_named(self._rx_loop, "marm-master-rx"),
                                           name="marm-master-rx", daemon=True)
        self._rx_thread.start()

    @property
    def rx_thread(self) -> threading.Thread | None:
        """The receiver thread (None before :meth:`start`)."""
        return self._rx_thread

    def disconnect(self) -> None:
        """Stop the receiver thread; the bus stays open (its owner shuts it down)."""
        self._running.clear()
        thread = self._rx_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(2.0)
        self._rx_thread = None

    def add_tap(self, tap: Any, *, batch: bool = False) -> None:
        """Call ``tap(msg)`` for every received frame (in the receiving thread); with
        ``batch``, ``tap(msgs)`` once for the frames received together."""
        if batch:
            self._batch_taps = [*self._batch_taps, tap]
        else:
            self._taps = [*self._taps, tap]

    def remove_tap(self, tap: Any) -> None:
        """Stop calling ``tap`` (no error if it was not added)."""
        # bound methods: equal, not identical
        self._taps = [t for t in self._taps if t != tap]
        self._batch_taps = [t for t in self._batch_taps if t != tap]

    def add_tx_tap(self, tap: Any, *, batch: bool = False) -> None:
        """Call ``tap(msg)`` for every frame sent (in the sender's thread, after the send;
        the cyclic loop reuses its RPDO messages: a tap that keeps one must copy it);
        with ``batch``, ``tap(msgs)`` once per batch sent."""
        if batch:
            self._tx_batch_taps = [*self._tx_batch_taps, tap]
        else:
            self._tx_taps = [*self._tx_taps, tap]

    def remove_tx_tap(self, tap: Any) -> None:
        """Stop calling ``tap`` for sent frames (no error if it was not added)."""
        self._tx_taps = [t for t in self._tx_taps if t != tap]
        self._tx_batch_taps = [t for t in self._tx_batch_taps if t != tap]

    def _tapped_sent(self, msgs: Sequence[can.Message]) -> None:
        for tap in self._tx_taps:
            for msg in msgs:
                try:
                    tap(msg)
                except Exception:
                    self._tap_failed("send tap", msg)
        for batch_tap in self._tx_batch_taps:
            try:
                batch_tap(msgs)
            except Exception:
                self._tap_failed("send tap", msgs[0])

    def _tap_failed(self, what: str, msg: can.Message) -> None:
        self.handler_errors += 1
        if self.handler_errors == 1:
            LOG.exception("%s failed on 0x%X", what, msg.arbitration_id)

    @property
    def awaiting_replies(self) -> bool:
        """Some thread waits for a confirmed service's answer (an SDO transfer): whoever
        owns ``bus.recv`` should dispatch frames as they come, not once per cycle."""
        return self._awaiting > 0

    @contextlib.contextmanager
    def awaiting_reply(self) -> Iterator[None]:
        """Mark the calling thread as waiting for an answer while in the block."""
        with self._awaiting_lock:
            self._awaiting += 1
        try:
            yield
        finally:
            with self._awaiting_lock:
                self._awaiting -= 1

    def pause_rx(self, timeout_s: float = 1.0) -> bool:
        """Park the receiver thread so that the caller can own ``bus.recv`` (the realtime
        cyclic loop receives in its own thread: one thread hop less per frame). The
        caller must pass every frame it receives to :meth:`dispatch` and call
        :meth:`resume_rx` when done.

        :return: True when the receiver thread is parked (False: it is not running).
        """
        thread = self._rx_thread
        if thread is None or not thread.is_alive():
            return False
        self._resume.clear()
        self._pause_request.set()
        if not self._parked.wait(timeout_s):
            self._pause_request.clear()
            return False
        return True

    def resume_rx(self) -> None:
        """Let the receiver thread own ``bus.recv`` again."""
        self._pause_request.clear()
        self._parked.clear()
        self._resume.set()

    def dispatch(self, msg: can.Message) -> None:
        """Hand one received frame to its fast handler, or to canopen, then to the taps.
        Handler exceptions are counted (the first one is logged), never raised."""
        self.dispatch_batch((msg,))

    def dispatch_batch(self, msgs: Sequence[can.Message]) -> None:
        """:meth:`dispatch` for frames received together: each to its handler, in order,
        then the taps (a batch tap once, with the frames that are not error or remote
        frames)."""
        self.frames_received += len(msgs)
        handlers = self.fast_handlers
        kept = []
        for msg in msgs:
            if msg.is_error_frame or msg.is_remote_frame:
                continue
            kept.append(msg)
            try:
                handler = handlers.get(msg.arbitration_id)
                if handler is not None:
                    handler(msg)
                else:
                    self.notify(msg.arbitration_id, msg.data, msg.timestamp)
                for tap in self._taps:
                    tap(msg)
            except Exception:
                self._tap_failed("fieldbus handler", msg)
        if kept:
            for batch_tap in self._batch_taps:
                try:
                    batch_tap(kept)
                except Exception:
                    self._tap_failed("fieldbus tap", kept[0])

    def _rx_loop(self) -> None:
        bus = self.bus
        assert bus is not None
        recv = bus.recv
        dispatch = self.dispatch
        while self._running.is_set():
            if self._pause_request.is_set():
                self._parked.set()
                while self._pause_request.is_set() and self._running.is_set():
                    self._resume.wait(0.1)
                    # a new pause may have come before this thread woke from the resume
                    # (resume_rx cleared the flag): it is still parked, say so again
                    if self._pause_request.is_set():
                        self._parked.set()
                self._parked.clear()
                continue
            try:
                msg = recv(_RECV_POLL_S)
            except (can.CanError, OSError, ValueError) as exc:
                if not self._running.is_set():
                    break
                LOG.warning("fieldbus receive failed: %s", exc)
                time.sleep(_RECV_POLL_S)
                continue
            if msg is not None:
                dispatch(msg)

    # --- sending --------------------------------------------------------------------

    def make_message(self, can_id: int, data: bytes | bytearray) -> can.Message:
        """A frame for this bus: FD flags and FD length padding when ``fd``."""
        if self.fd:
            size = len(data)
            if size > 8:
                length = fd_length(size)
                if length != size:
                    data = bytes(data) + bytes(length - size)
            return can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF,
                               is_fd=True, bitrate_switch=self.bitrate_switch)
        return can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF)

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        """Send one frame (canopen's SDO, NMT and SYNC code call this).

        :raises can.CanError: the bus refused the frame or the send timed out.
        """
        if self.bus is None:
            raise MasterError("the fieldbus is closed")
        if remote:
            msg = can.Message(arbitration_id=can_id, is_remote_frame=True,
                              is_extended_id=can_id > 0x7FF)
        else:
            msg = self.make_message(can_id, data)
        with self.send_lock:
            self.bus.send(msg, timeout=self.send_timeout_s)
        if self._tx_taps or self._tx_batch_taps:
            self._tapped_sent((msg,))

    def send_batch(self, msgs: Sequence[can.Message]) -> None:
        """Send several frames, in one write when the bus supports ``send_batch``.

        :raises can.CanError: the bus refused a frame or the send timed out.
        """
        bus = self.bus
        if bus is None:
            raise MasterError("the fieldbus is closed")
        with self.send_lock:
            if self._batch is not None:
                self._batch(msgs, timeout=self.send_timeout_s)
            else:
                send = bus.send
                timeout = self.send_timeout_s
                for msg in msgs:
                    send(msg, timeout=timeout)
        if self._tx_taps or self._tx_batch_taps:
            self._tapped_sent(msgs)
