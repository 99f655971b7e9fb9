"""Small widgets textual does not ship: a horizontal :class:`Slider` and a labelled
:class:`Trace` (a Sparkline with its name, latest value and range)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

from rich.text import Text
from textual import events
from textual.app import ComposeResult
from textual.binding import Binding, BindingType
from textual.message import Message
from textual.widget import Widget
from textual.widgets import Label, Sparkline

__all__ = ["Slider", "Trace"]


class Slider(Widget, can_focus=True):
    """A value in ``[minimum, maximum]``: arrows step it (shift: ten steps), Home/End go
    to the ends, a click or a drag puts it under the mouse. Each change posts
    :class:`Slider.Changed` (not when set with ``notify=False``)."""

    DEFAULT_CSS = """
    Slider {
        height: 1;
        width: 1fr;
        min-width: 10;
    }
    Slider:focus {
        background: $boost;
    }
    """

    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("left", "step(-1)", "−", show=False),
        Binding("right", "step(1)", "+", show=False),
        Binding("shift+left", "step(-10)", "−−", show=False),
        Binding("shift+right", "step(10)", "++", show=False),
        Binding("home", "to_end(0)", "min", show=False),
        Binding("end", "to_end(1)", "max", show=False),
    ]

    class Changed(Message):
        """The slider's value changed (by the user)."""

        def __init__(self, slider: Slider, value: float) -> None:
            super().__init__()
            self.slider = slider
            self.value = value

        @property
        def control(self) -> Slider:
            """The slider."""
            return self.slider

    def __init__(self, minimum: float, maximum: float, value: float, *, step: float,
                 name: str | None = None, id: str | None = None,
                 classes: str | None = None, disabled: bool = False) -> None:
        super().__init__(name=name, id=id, classes=classes, disabled=disabled)
        if not (math.isfinite(minimum) and math.isfinite(maximum) and maximum > minimum):
            raise ValueError(f"slider range {minimum}..{maximum} is empty or unbounded")
        self.minimum = float(minimum)
        self.maximum = float(maximum)
        self.step = float(step)
        self._value = self._clamp(value)
        self._dragging = False

    @property
    def value(self) -> float:
        """The current value."""
        return self._value

    def _clamp(self, value: float) -> float:
        return min(max(float(value), self.minimum), self.maximum)

    def set_value(self, value: float, *, notify: bool = True) -> None:
        """Set the value (clamped); post :class:`Changed` if it changed and ``notify``."""
        new = self._clamp(value)
        if new == self._value:
            return
        self._value = new
        self.refresh()
        if notify:
            self.post_message(self.Changed(self, new))

    def action_step(self, steps: int) -> None:
        """Move by ``steps`` steps."""
        self.set_value(self._value + steps * self.step)

    def action_to_end(self, end: int) -> None:
        """Go to the minimum (0) or the maximum (1)."""
        self.set_value(self.maximum if end else self.minimum)

    def _value_at(self, x: int) -> float:
        width = max(1, self.content_size.width - 1)
        frac = min(max(x / width, 0.0), 1.0)
        return self.minimum + frac * (self.maximum - self.minimum)

    def on_mouse_down(self, event: events.MouseDown) -> None:
        """Start a drag: the value follows the mouse."""
        self._dragging = True
        self.capture_mouse()
        self.set_value(self._value_at(event.x))

    def on_mouse_move(self, event: events.MouseMove) -> None:
        """Drag."""
        if self._dragging:
            self.set_value(self._value_at(event.x))

    def on_mouse_up(self, event: events.MouseUp) -> None:
        """End a drag."""
        if self._dragging:
            self._dragging = False
            self.release_mouse()

    def render(self) -> Text:
        """``━━━━━━●──────``."""
        width = max(3, self.content_size.width)
        frac = (self._value - self.minimum) / (self.maximum - self.minimum)
        knob = round(frac * (width - 1))
        text = Text()
        text.append("━" * knob, style="bold cyan")
        text.append("●", style="bold white" if self.has_focus else "bold cyan")
        text.append("─" * (width - knob - 1), style="dim")
        return text


class Trace(Widget):
    """A named live plot: ``name  latest [min..max]`` over a Sparkline of the values."""

    DEFAULT_CSS = """
    Trace {
        height: 2;
        width: 1fr;
        margin: 0 1 0 0;
    }
    Trace > Label {
        width: 1fr;
        height: 1;
        color: $text-muted;
    }
    Trace > Sparkline {
        height: 1;
    }
    """

    def __init__(self, title: str, unit: str, *, fmt: str = "{:+.3f}",
                 id: str | None = None) -> None:
        super().__init__(id=id)
        self.title = title
        self.unit = unit
        self.fmt = fmt
        self.values: list[float] = []

    def compose(self) -> ComposeResult:
        """A label and a sparkline."""
        yield Label(f"{self.title} —", markup=False)
        yield Sparkline([])

    def update_values(self, values: Sequence[float]) -> None:
        """Show these values (oldest first)."""
        clean = [v for v in values if math.isfinite(v)]
        self.values = clean
        label = self.query_one(Label)
        if not clean:
            label.update(f"{self.title} —")
            self.query_one(Sparkline).data = []
            return
        f = self.fmt
        label.update(f"{self.title} {f.format(clean[-1])} {self.unit} "
                     f"[{f.format(min(clean))}..{f.format(max(clean))}]")
        self.query_one(Sparkline).data = clean
