"""``MarmGui``: the textual application with the pages of the paper's GUI (figure 12).

Three pages (F1-F3) over one connected :class:`~marmctl.client.MarmClient`, a status line
and a message area:

* **Motor Reference** (:mod:`marmctl.gui.reference`): pick joints, start their
  controllers in position, impedance or idle mode with 5 editable gains, release and
  engage brakes, move joints with sliders or typed targets, stop the references, stop
  the controllers;
* **Motor Measured Data** (:mod:`marmctl.gui.measured`): the monitor's telemetry and live
  plots of the chosen joints;
* **Bus** (:mod:`marmctl.gui.bus`): the slaves and an SDO browser by EDS name.

Threads: blocking client commands run in worker threads, one at a time
(:meth:`MarmGui.act`); their outcome comes back as a message on the app's loop. The
reference stream has its own thread (:mod:`marmctl.gui.streamer`). A timer redraws the
visible page a few times a second and shows the model's notices (safety events, a
stopped stream). Every failure is a line in the message area (errors also as a toast),
never a traceback.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.css.query import NoMatches
from textual.message import Message
from textual.widgets import Footer, RichLog, Static, TabbedContent, TabPane, Tabs

from marmctl.errors import MarmError
from marmctl.gui.bus import BusPage
from marmctl.gui.measured import MeasuredPage
from marmctl.gui.model import GuiModel
from marmctl.gui.reference import ReferencePage

__all__ = ["ActionDone", "MarmGui"]

_LEVEL_STYLE = {"ok": "green", "info": "", "warning": "yellow", "error": "bold red"}
_REPEAT_S = 2.0  #: a message repeated within this long is shown once


class ActionDone(Message):
    """A worker finished an action (posted from its thread)."""

    def __init__(self, label: str, ok: bool, text: str, result: Any,
                 then: Callable[[Any], object] | None,
                 fail: Callable[[str], object] | None = None) -> None:
        super().__init__()
        self.label = label
        self.ok = ok
        self.text = text
        self.result = result
        self.then = then
        self.fail = fail


@dataclass(frozen=True)
class Said:
    """One line of the message area (kept for scripts and tests)."""

    level: str
    text: str
    at_s: float


class MarmGui(App[None]):
    """The marmctl GUI.

    :param model: the actions and data of one connected client.
    :param server: ``host:port`` for the status line.
    :param refresh_s: redraw period of the visible page.
    :param configured: ``{node id: (name, device class, EDS file)}`` of the robot
        configuration (the Bus page lists absent nodes too).
    """

    TITLE = "marmctl gui"
    CSS = """
    #status { height: 1; background: $panel; padding: 0 1; }
    TabbedContent { height: 1fr; }
    #messages { height: 7; border-top: solid $primary; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("f1", "page('reference')", "Motor Reference", priority=True),
        Binding("f2", "page('measured')", "Measured Data", priority=True),
        Binding("f3", "page('bus')", "Bus", priority=True),
        Binding("ctrl+q", "quit", "Quit", priority=True),
    ]

    def __init__(self, model: GuiModel, *, server: str = "", refresh_s: float = 0.25,
                 configured: dict[int, tuple[str, str, str]] | None = None) -> None:
        super().__init__()
        self.model = model
        self.server = server
        self.refresh_s = refresh_s
        self.configured = configured or {}
        self.messages: list[Said] = []
        self.busy: str | None = None
        self._action_lock = threading.Lock()
        self._closed = False
        self._redraw_error = ""
        self.closing: list[str] = []  #: what :meth:`shutdown` did

    def compose(self) -> ComposeResult:
        """Status line, the three pages, messages, key bar."""
        yield Static("", id="status")
        with TabbedContent(initial="reference"):
            with TabPane("Motor Reference (F1)", id="reference"):
                yield ReferencePage()
            with TabPane("Motor Measured Data (F2)", id="measured"):
                yield MeasuredPage()
            with TabPane("Bus (F3)", id="bus"):
                yield BusPage()
        yield RichLog(id="messages", wrap=True, markup=False, highlight=False)
        yield Footer()

    def on_mount(self) -> None:
        """Start the redraw timer."""
        c = self.model.client
        where = self.server or f"{c.host}:{c.port}"
        # after the first layout (the message area knows its width)
        self.call_after_refresh(
            self.say, "info", f"connected to {where} as {c.role.name.lower()}, period "
            f"{c.period_s * 1e3:.2f} ms")
        self.call_after_refresh(
            self.say, "info", "F1-F3: pages · Ctrl+Q: quit (stops references, brakes, "
            "controllers)")
        self.set_interval(self.refresh_s, self.tick)
        self.tick()

    # -- messages ---------------------------------------------------------------------

    def say(self, level: str, text: str) -> None:
        """Add one line to the message area (``ok``, ``info``, ``warning``, ``error``);
        errors and warnings also pop up as a toast."""
        now = time.monotonic()
        last = self.messages[-1] if self.messages else None
        self.messages.append(Said(level, text, now))
        if last is not None and last.text == text and now - last.at_s < _REPEAT_S:
            return  # the same line again (a key held down): shown once
        stamp = time.strftime("%H:%M:%S")
        line = Text(f"{stamp} ", style="dim")
        line.append(text, style=_LEVEL_STYLE.get(level, ""))
        with contextlib.suppress(Exception):  # before mount / after unmount
            self.query_one("#messages", RichLog).write(line)
        if level in ("error", "warning"):
            self.notify(text, severity="error" if level == "error" else "warning",
                        timeout=8 if level == "error" else 5)

    def errors(self) -> list[str]:
        """The error lines shown so far."""
        return [m.text for m in self.messages if m.level == "error"]

    # -- actions ----------------------------------------------------------------------

    def act(self, label: str, fn: Callable[[], Any], *,
            then: Callable[[Any], object] | None = None,
            fail: Callable[[str], object] | None = None,
            describe: Callable[[Any], str] | None = None) -> None:
        """Run ``fn`` (a blocking client action) in a worker thread, one action at a
        time; its result (a ``str`` is the message, else ``describe(result)``) or its
        error becomes a message; ``then(result)`` (after a success) or ``fail(message)``
        (after an error) runs on the app's loop."""
        self.run_worker(lambda: self._run_action(label, fn, then, fail, describe),
                        thread=True, group="actions", exit_on_error=False)

    def _run_action(self, label: str, fn: Callable[[], Any],
                    then: Callable[[Any], object] | None,
                    fail: Callable[[str], object] | None,
                    describe: Callable[[Any], str] | None) -> None:
        with self._action_lock:
            self.busy = label
            try:
                result = fn()
            except MarmError as exc:
                done = ActionDone(label, False, f"{label}: {exc}", None, None, fail)
            except Exception as exc:  # a bug: say it, keep the GUI alive
                done = ActionDone(label, False, f"{label}: internal error: "
                                                f"{type(exc).__name__}: {exc}", None, None,
                                  fail)
            else:
                text = describe(result) if describe is not None else \
                    result if isinstance(result, str) else ""
                done = ActionDone(label, True, text, result, then)
            finally:
                self.busy = None
        with contextlib.suppress(RuntimeError):  # the loop is gone (quitting)
            self.post_message(done)

    def on_action_done(self, message: ActionDone) -> None:
        """Show an action's outcome and run its continuation."""
        if message.text:
            self.say("ok" if message.ok else "error", message.text)
        try:
            if message.ok and message.then is not None:
                message.then(message.result)
            elif not message.ok and message.fail is not None:
                message.fail(message.text)
        except MarmError as exc:
            self.say("error", f"{message.label}: {exc}")
        except Exception as exc:  # a bug: say it, keep the GUI alive
            self.say("error", f"{message.label}: internal error: {type(exc).__name__}: "
                              f"{exc}")
        self.tick()

    def action_page(self, page: str) -> None:
        """Show a page (F1-F3)."""
        tabs = self.query_one(TabbedContent)
        # a focused widget of the old page would bring its page back: focus the tabs
        self.set_focus(tabs.query_one(Tabs), scroll_visible=False)
        tabs.active = page
        self.tick()

    # -- redraw -----------------------------------------------------------------------

    def tick(self) -> None:
        """Show new notices, the status line and the visible page."""
        if self._closed:
            return
        for n in self.model.drain_notices():
            self.say(n.level, n.text)
        try:
            snap = self.model.snapshot()
            self.query_one("#status", Static).update(self._status_line(snap))
            active = self.query_one(TabbedContent).active
            if active == "reference":
                self.query_one(ReferencePage).refresh_from(snap)
            elif active == "measured":
                self.query_one(MeasuredPage).refresh_from(snap)
            elif active == "bus":
                self.query_one(BusPage).refresh_from(snap)
        except NoMatches:  # a page is being rebuilt: the next tick draws it
            pass
        except Exception as exc:  # a bug: say it once, keep the GUI alive
            text = f"redraw failed: {type(exc).__name__}: {exc}"
            if text != self._redraw_error:
                self._redraw_error = text
                self.say("error", text)

    def _status_line(self, snap: Any) -> Text:
        m = self.model
        c = m.client
        line = Text()
        line.append(self.server or f"{c.host}:{c.port}", style="bold")
        line.append(f"  client {c.state.name}")
        st = snap.status
        if st is not None:
            line.append(f"  server {st.state.name}")
            if st.ref_period_mean_s > 0:
                line.append(f"  refs {1.0 / st.ref_period_mean_s:.0f} Hz")
        s = m.streamer
        if s is not None and s.running:
            line.append(f"  streaming {', '.join(map(str, s.ids))}", style="cyan")
        if not snap.alive:
            line.append("  NOT ALIVE", style="bold white on red")
        ev = c.last_safety_event
        if ev is not None and c.state.name == "MOTORS_STOPPED":
            line.append(f"  last safety event {ev.cause.name}", style="bold red")
        if self.busy:
            line.append(f"  … {self.busy}", style="yellow")
        return line

    # -- shutdown ---------------------------------------------------------------------

    async def action_quit(self) -> None:
        """Stop the references (LAST_REF), then leave (the caller stops the motors)."""
        self.shutdown()
        self.exit()

    def shutdown(self) -> list[str]:
        """Stop the stream (LAST_REF) and the collectors (once); what was done."""
        if not self._closed:
            self._closed = True
            self.closing = self.model.close()
            for line in self.closing:
                self.messages.append(Said("info", line, time.monotonic()))
        return self.closing

    def on_unmount(self) -> None:
        """Whatever ended the app, stop the stream."""
        self.shutdown()
