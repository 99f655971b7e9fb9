"""The Motor Reference page: start controllers, brakes, move joints, stop.

Left: the joints to act on (a selection list of the drives), the control mode (position,
impedance, idle), the 5 gains of the mode (defaults filled in, editable), the speed
limit of a move and the action buttons. Right: one row per started joint with its
measured position and brake, a slider and a typed target (Enter or ``send``). A slider
or a target starts the reference stream (every started position/impedance joint, from
its measured position, at the client's period); ``Stop refs`` ends it with LAST_REF.
The buttons act on the picked joints, or on every started joint when none is picked
(``Reset faults``: a CiA 402 fault reset of the picked drives, or of every drive, while
no controller runs). Idle starts the controllers enabled with no torque (brakes stay
engaged: an idle joint's brake is not released).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, cast

from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.widget import Widget
from textual.widgets import (
    Button,
    Input,
    Label,
    RadioButton,
    RadioSet,
    SelectionList,
    Static,
)

from marmctl.client import DEFAULT_GAINS
from marmctl.errors import MarmError
from marmctl.gui.model import GUI_MODES, gain_labels
from marmctl.gui.widgets import Slider
from marmctl.protocol.messages import BrakeStatus, ControlMode

if TYPE_CHECKING:
    from marmctl.control.telemetry import Snapshot
    from marmctl.gui.app import MarmGui

__all__ = ["JointRow", "ReferencePage"]

_BRAKE_STYLE = {BrakeStatus.RELEASED: "green", BrakeStatus.ENGAGED: "yellow",
                BrakeStatus.ERROR: "bold white on red", BrakeStatus.UNKNOWN: "dim"}
_STOP_ACTIONS = ("stop references", "stop controllers")


def _gui(widget: Widget) -> MarmGui:
    return cast("MarmGui", widget.app)


class JointRow(Vertical):
    """One started joint: name, measured position and brake, target, send; a slider."""

    DEFAULT_CSS = """
    JointRow { height: 2; margin: 0 0 1 0; }
    JointRow > Horizontal { height: 1; }
    JointRow .name { width: 16; }
    JointRow .measured { width: 1fr; height: 1; }
    JointRow Input { width: 12; }
    JointRow Button { width: 8; margin: 0 0 0 1; }
    JointRow > Slider { width: 1fr; }
    """

    def __init__(self, joint: int, name: str, position: float, low: float,
                 high: float) -> None:
        super().__init__(id=f"row-{joint}")
        self.joint = joint
        self.joint_name = name
        self.low, self.high = low, high
        self.position = position

    def compose(self) -> ComposeResult:
        """The row's widgets."""
        with Horizontal():
            yield Label(f"{self.joint} {self.joint_name}", classes="name", markup=False)
            yield Static("", id=f"measured-{self.joint}", classes="measured")
            yield Input(f"{self.position:+.4f}", id=f"target-{self.joint}", type="number",
                        placeholder="rad", compact=True)
            yield Button("send", id=f"send-{self.joint}", variant="primary", compact=True)
        slider = Slider(self.low, self.high, self.position, step=0.01,
                        id=f"slider-{self.joint}")
        slider.tooltip = (f"{self.low:+.3f}..{self.high:+.3f} rad; arrows 0.01 rad, "
                          "shift+arrows 0.1 rad, Home/End, click or drag")
        yield slider

    def show(self, record: Any | None) -> None:
        """Show the joint's latest MOTOR_STATUS record."""
        from rich.text import Text
        from textual.css.query import NoMatches

        try:
            label = self.query_one(f"#measured-{self.joint}", Static)
        except NoMatches:  # not composed yet
            return
        if record is None:
            label.update(Text("no telemetry", style="dim"))
            return
        brake = BrakeStatus(int(record["brake_status"]) & 0b11)
        text = Text(f"{float(record['link_position_rad']):+.4f} ")
        text.append(brake.name.lower(), style=_BRAKE_STYLE[brake])
        if int(record["fault_bits"]):
            text.append(" FAULT", style="bold white on red")
        label.update(text)


class ReferencePage(Widget):
    """The Motor Reference page (see the module docstring)."""

    DEFAULT_CSS = """
    ReferencePage { layout: horizontal; height: 1fr; }
    ReferencePage #ref-controls { width: 52; height: 1fr; padding: 0 1; }
    ReferencePage #joints { height: 10; }
    ReferencePage #mode { width: 100%; layout: horizontal; }
    ReferencePage .gains { height: 2; }
    ReferencePage .gain { width: 1fr; height: 2; margin: 0 1 0 0; }
    ReferencePage .gain > Label { color: $text-muted; }
    ReferencePage .line { height: 1; margin: 1 0 0 0; }
    ReferencePage .line > Label { width: 13; }
    ReferencePage .line > Input { width: 1fr; }
    ReferencePage .buttons { height: 1; margin: 1 0 0 0; }
    ReferencePage .buttons > Button { width: 1fr; margin: 0 1 0 0; }
    ReferencePage #joint-rows { width: 1fr; height: 1fr; padding: 0 1; }
    ReferencePage .title { text-style: bold; margin: 1 0 0 0; }
    ReferencePage #rows-title { margin: 0 0 1 0; }
    """

    def compose(self) -> ComposeResult:
        """Controls on the left, joint rows on the right."""
        with VerticalScroll(id="ref-controls"):
            yield Label("Joints (space toggles)", classes="title")
            yield SelectionList[int](id="joints", compact=True)
            yield Label("Control mode", classes="title")
            with RadioSet(id="mode", compact=True):
                for k, mode in enumerate(GUI_MODES):
                    yield RadioButton(mode.name.lower(), value=k == 0,
                                      id=f"mode-{mode.name.lower()}", compact=True)
            yield Label("Gains", classes="title")
            labels = gain_labels(ControlMode.POSITION)
            defaults = DEFAULT_GAINS[ControlMode.POSITION]
            with Horizontal(classes="gains"):
                for k in range(5):
                    with Vertical(classes="gain"):
                        yield Label(labels[k], id=f"gain-label-{k}")
                        yield Input(f"{defaults[k]:g}", id=f"gain-{k}", type="number",
                                    compact=True)
            with Horizontal(classes="line"):
                yield Label("speed rad/s")
                yield Input("0.5", id="speed", type="number", compact=True)
            with Horizontal(classes="buttons"):
                yield Button("Start", id="start", variant="success", compact=True)
                yield Button("Set gains", id="set-gains", compact=True)
                yield Button("Reset faults", id="reset-faults", compact=True)
            with Horizontal(classes="buttons"):
                yield Button("Release brakes", id="release", variant="warning",
                             compact=True)
                yield Button("Engage brakes", id="engage", compact=True)
            with Horizontal(classes="buttons"):
                yield Button("Stop refs", id="stop-refs", variant="primary", compact=True)
                yield Button("Stop controllers", id="stop-motors", variant="error",
                             compact=True)
        with VerticalScroll(id="joint-rows"):
            yield Label("Started joints: none (pick joints, a mode and Start)",
                        id="rows-title", classes="title")

    def on_mount(self) -> None:
        """Fill the joint list."""
        model = _gui(self).model
        joints = self.query_one("#joints", SelectionList)
        for i in model.drives:
            joints.add_option((f"{i} {model.names.get(i, '')}".rstrip(), i))

    # -- inputs -------------------------------------------------------------------------

    @property
    def picked(self) -> list[int]:
        """The joints picked in the list."""
        return sorted(cast("list[int]", self.query_one("#joints", SelectionList).selected))

    @property
    def mode(self) -> ControlMode:
        """The chosen control mode."""
        pressed = self.query_one("#mode", RadioSet).pressed_index
        return GUI_MODES[max(0, pressed)]

    def gains(self) -> tuple[float, ...]:
        """The 5 gains typed.

        :raises MarmError: one is not a finite number.
        """
        out: list[float] = []
        for k in range(5):
            text = self.query_one(f"#gain-{k}", Input).value.strip()
            try:
                g = float(text)
            except ValueError:
                g = math.nan
            if not math.isfinite(g):
                label = self.query_one(f"#gain-label-{k}", Label).content
                raise MarmError(f"gain {k + 1} ({label}): {text!r} is not a number")
            out.append(g)
        return tuple(out)

    def on_radio_set_changed(self, event: RadioSet.Changed) -> None:
        """A new mode: its gain names and default gains."""
        mode = GUI_MODES[event.index]
        defaults = DEFAULT_GAINS.get(mode, (0.0,) * 5)
        for k, name in enumerate(gain_labels(mode)):
            self.query_one(f"#gain-label-{k}", Label).update(name)
            self.query_one(f"#gain-{k}", Input).value = f"{defaults[k]:g}"

    def on_button_pressed(self, event: Button.Pressed) -> None:
        """The action buttons and the rows' send buttons."""
        bid = event.button.id or ""
        gui = _gui(self)
        model = gui.model
        picked = self.picked
        try:
            if bid == "start":
                mode, gains = self.mode, self.gains()
                gui.act("start", lambda: model.start(picked, mode, gains),
                        then=lambda _: self.rebuild_rows())
            elif bid == "set-gains":
                gains = self.gains()
                gui.act("set gains", lambda: model.set_gains(picked, gains))
            elif bid == "reset-faults":
                gui.act("reset faults", lambda: model.reset_faults(picked))
            elif bid == "release":
                gui.act("release brakes", lambda: model.release_brakes(picked))
            elif bid == "engage":
                gui.act("engage brakes", lambda: model.engage_brakes(picked))
            elif bid == "stop-refs":
                gui.act("stop references", model.stop_references)
            elif bid == "stop-motors":
                gui.act("stop controllers", lambda: model.stop_motors(picked),
                        then=lambda _: self.rebuild_rows())
            elif bid.startswith("send-"):
                joint = int(bid.removeprefix("send-"))
                self._send_typed(joint)
        except MarmError as exc:
            gui.say("error", str(exc))

    def on_input_submitted(self, event: Input.Submitted) -> None:
        """Enter in a row's target sends it; in the speed field sets the speed."""
        iid = event.input.id or ""
        if iid.startswith("target-"):
            self._send_typed(int(iid.removeprefix("target-")))
        elif iid == "speed":
            try:
                self._read_speed()
            except MarmError as exc:
                _gui(self).say("error", str(exc))

    def _read_speed(self) -> None:
        text = self.query_one("#speed", Input).value
        try:
            speed = float(text)
        except ValueError:
            speed = math.nan
        if not (math.isfinite(speed) and speed > 0):
            raise MarmError(f"speed: {text!r} is not a positive number of rad/s")
        _gui(self).model.speed_rad_s = speed

    def _send_typed(self, joint: int) -> None:
        gui = _gui(self)
        text = self.query_one(f"#target-{joint}", Input).value
        try:
            target = float(text)
        except ValueError:
            gui.say("error", f"joint {joint}: target {text!r} is not a number of rad")
            return
        try:
            self._read_speed()
        except MarmError as exc:
            gui.say("error", str(exc))
            return
        if self._target(joint, target, quiet=False):
            self.query_one(f"#slider-{joint}", Slider).set_value(target, notify=False)

    def on_slider_changed(self, event: Slider.Changed) -> None:
        """A slider moved: its joint follows smoothly."""
        sid = event.slider.id or ""
        if not sid.startswith("slider-"):
            return
        joint = int(sid.removeprefix("slider-"))
        if self._target(joint, event.value, quiet=True):
            self.query_one(f"#target-{joint}", Input).value = f"{event.value:+.4f}"
            return
        # refused: the slider shows where the joint goes (or is) again
        streamer = _gui(self).model.streamer
        targets = streamer.targets() if streamer is not None and streamer.running else {}
        status = _gui(self).model.client.motor(joint)
        back = targets.get(joint, status.link_position_rad if status is not None else None)
        if back is not None:
            event.slider.set_value(float(back), notify=False)

    def _target(self, joint: int, target: float, *, quiet: bool) -> bool:
        """Set a target now (it never waits for the network); False if refused."""
        gui = _gui(self)
        if gui.busy in _STOP_ACTIONS:
            gui.say("warning", f"joint {joint}: not sent, {gui.busy} is running")
            return False
        try:
            text = gui.model.set_target(joint, target)
        except MarmError as exc:
            gui.say("error", str(exc))
            return False
        if not quiet or "streaming" in text:
            gui.say("ok", text)
        return True

    # -- rows ---------------------------------------------------------------------------

    def rebuild_rows(self) -> None:
        """One row per started joint (after start/stop)."""
        self.run_worker(self._rebuild_rows(), group="rows")

    async def _rebuild_rows(self) -> None:
        model = _gui(self).model
        c = model.client
        box = self.query_one("#joint-rows", VerticalScroll)
        await box.remove_children(JointRow)
        started = c.started_motors
        title = self.query_one("#rows-title", Label)
        if not started:
            title.update("Started joints: none (pick joints, a mode and Start)")
            return
        title.update("Started joints: " + ", ".join(
            f"{i} {s.control_mode.name.lower()}" for i, s in sorted(started.items())))
        rows: list[Widget] = []
        for i, spec in sorted(started.items()):
            if spec.control_mode not in (ControlMode.POSITION, ControlMode.IMPEDANCE):
                continue
            status = c.motor(i)
            pos = float(status.link_position_rad) if status is not None else 0.0
            lim = model.limits.get(i)
            low, high = (lim.low_rad, lim.high_rad) if lim is not None and lim.bounded \
                else (pos - math.pi, pos + math.pi)
            rows.append(JointRow(i, model.names.get(i, ""), min(max(pos, low), high),
                                 low, high))
        if rows:
            await box.mount_all(rows)
        self.refresh_from(model.snapshot())

    def refresh_from(self, snap: Snapshot) -> None:
        """Show the measured positions and brakes of the rows' joints."""
        t = snap.motors
        rows = list(self.query(JointRow))
        if not rows:
            return
        records = {} if t is None else {int(r["motor_id"]): r for r in t.records}
        for row in rows:
            row.show(records.get(row.joint))
