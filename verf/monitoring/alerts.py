"""Alerts over a run: a k-of-n rule with hysteresis, and a separate blind state.

Every checked frame ends in one decision: ``accept`` (the estimate is judged within epsilon),
``reject`` (judged outside) or ``cannot-verify`` (the monitors could not check it: a blank image,
no texture, no matches). A single rejection is noise; a run of them is news. So:

- the **alert** is raised when at least ``k`` of the last ``n`` *verified* frames were rejected, and
  cleared after ``m`` consecutive accepted frames;
- the **blind** state is raised after ``blind_after`` consecutive cannot-verify frames and cleared by
  the next verified frame. Cannot-verify frames never count as good: they neither fill the alert
  window nor clear an alert, so a dead camera keeps an alert standing and shows up as blind, never
  as silence.

Frames that were not checked at all (skipped by the real-time budget, or without an estimate) do
not change either state.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal

from verf.config_checks import check_types
from verf.errors import InvalidInputError

Decision = Literal["accept", "reject", "cannot-verify"]
DECISIONS = ("accept", "reject", "cannot-verify")


@dataclass(frozen=True)
class AlertConfig:
    """The alert rule's parameters (one set for every run)."""

    k: int = 2
    """Raise the alert when at least k of the last n verified frames were rejected."""
    n: int = 3
    """Length of the window of verified frames."""
    m: int = 2
    """Clear the alert after m consecutive accepted frames."""
    blind_after: int = 2
    """Raise the blind state after this many consecutive cannot-verify frames."""

    def __post_init__(self) -> None:
        check_types(self)
        for name in ("k", "n", "m", "blind_after"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise InvalidInputError(f"alert rule: {name} must be a whole number >= 1, got {v!r}")
        if self.k > self.n:
            raise InvalidInputError(f"alert rule: k ({self.k}) cannot exceed the window n ({self.n})")


@dataclass
class AlertState:
    """The alert and blind state after a frame, and what changed at it."""

    alert: bool = False
    blind: bool = False
    events: list[str] = field(default_factory=list)
    """Any of 'alert-raised', 'alert-cleared', 'blind-raised', 'blind-cleared' that happened at this frame."""
    window_rejects: int = 0
    """Rejections among the last n verified frames."""
    clean_run: int = 0
    """Consecutive accepted frames so far (while the alert stands, m of them clear it)."""
    blind_run: int = 0
    """Consecutive cannot-verify frames so far."""

    @property
    def label(self) -> str:
        """'ok', 'alert', 'blind' or 'alert+blind'."""
        if self.alert and self.blind:
            return "alert+blind"
        return "alert" if self.alert else ("blind" if self.blind else "ok")


class AlertTracker:
    """Feeds frame decisions, in order, through the k-of-n rule and the blind rule."""

    def __init__(self, config: AlertConfig = AlertConfig()):
        self.config = config
        self.window: deque[bool] = deque(maxlen=config.n)  # True = rejected, verified frames only
        self.alert = False
        self.blind = False
        self.clean_run = 0
        self.blind_run = 0

    def update(self, decision: Decision | None) -> AlertState:
        """One frame's decision (None: the frame was not checked) -> the state after it."""
        cfg = self.config
        events: list[str] = []
        if decision is not None and decision not in DECISIONS:
            raise InvalidInputError(f"decision must be one of {DECISIONS} or None, got {decision!r}")
        if decision == "cannot-verify":
            self.blind_run += 1
            if not self.blind and self.blind_run >= cfg.blind_after:
                self.blind = True
                events.append("blind-raised")
        elif decision in ("accept", "reject"):
            self.blind_run = 0
            if self.blind:
                self.blind = False
                events.append("blind-cleared")
            rejected = decision == "reject"
            self.window.append(rejected)
            self.clean_run = 0 if rejected else self.clean_run + 1
            if not self.alert and sum(self.window) >= cfg.k:
                self.alert = True
                events.append("alert-raised")
            elif self.alert and self.clean_run >= cfg.m:
                self.alert = False
                self.window.clear()  # start afresh: old rejections must not re-raise it at once
                events.append("alert-cleared")
        return AlertState(alert=self.alert, blind=self.blind, events=events, window_rejects=int(sum(self.window)),
                          clean_run=self.clean_run, blind_run=self.blind_run)
