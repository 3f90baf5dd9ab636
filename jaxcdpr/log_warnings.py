"""The warnings of estimating a log (:func:`jaxcdpr.estimation.estimate_log`,
:func:`jaxcdpr.log_smoothing.smooth_log`): runs of a condition tracked across chunks
(:class:`EventTracker`): a cable toward slack, innovations inconsistent over a window
(:func:`windowed_nis`), an encoder rejected by the gate for long or stuck."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxcdpr.robot import Robot

__all__ = [
    "SLACK_THRESHOLD",
    "NIS_WINDOW",
    "NIS_FACTOR",
    "WindowedNIS",
    "windowed_nis",
    "EventTracker",
    "slack_events",
    "longest_event",
    "blind_run",
    "stuck_flags",
    "SLACK_HINT",
    "REJECTED_HINT",
    "STUCK_HINT",
]


#: The "slack" warning: an estimated tension below this, N.
SLACK_THRESHOLD = 1.0
#: The "inconsistent" warning: the NIS averaged over this long (s) ...
NIS_WINDOW = 0.2
#: ... above this many times its degrees of freedom.
NIS_FACTOR = 3.0


class WindowedNIS(NamedTuple):
    """The NIS averaged over a trailing window (:func:`windowed_nis`), per row.

    Attributes:
      mean: ``(T,)`` mean NIS of the window's measured rows (NaN where fewer than half the
        window's rows were measured). dof: ``(T,)`` mean degrees of freedom per measured row.
      rows: ``(T,)`` measured rows in the window. flag: ``(T,)`` the window's NIS sum exceeds
        ``factor`` times its degrees of freedom (the ``"inconsistent"`` warning).
    """

    mean: np.ndarray
    dof: np.ndarray
    rows: np.ndarray
    flag: np.ndarray


def windowed_nis(nis, observed, dof, window: int, factor: float = NIS_FACTOR) -> WindowedNIS:
    """The trailing-window NIS behind the ``"inconsistent"`` warning of :func:`estimate_log`.

    Args:
      nis: ``(T,)`` NIS per row. observed: ``(T,)`` 1 where every encoder read, else 0 (only
        those rows count). dof: ``(T,)`` the readings of each row (encoders plus the other
        sensors' finite components): the NIS's degrees of freedom.
      window: rows per window (``round(NIS_WINDOW / dt)``, at least 1).
      factor: the warning's threshold, times the degrees of freedom.

    Returns:
      :class:`WindowedNIS`. The window's NIS sum is chi-square with ``rows * dof`` degrees of
      freedom for a consistent filter; a full window (at least half its rows measured) is
      flagged above ``factor`` times that.
    """
    nis, observed = np.asarray(nis, dtype=float), np.asarray(observed, dtype=float)
    dof = np.asarray(dof, dtype=float)
    kernel = np.ones(window)
    total = np.convolve(np.where(observed > 0, nis, 0.0), kernel)[: len(nis)]
    n_obs = np.convolve(observed, kernel)[: len(observed)]
    dofs = np.convolve(dof * observed, kernel)[: len(observed)]
    full = n_obs >= window / 2
    mean = np.where(full, total / np.maximum(n_obs, 1), np.nan)
    return WindowedNIS(mean, dofs / np.maximum(n_obs, 1), n_obs, full & (total > factor * dofs))


class EventTracker:
    """Runs of a condition over time, tracked across chunks; runs closer than ``gap`` merge.

    ``finish``: applied to each event when it closes (e.g. :func:`inconsistency_hint`, from
    the sums of the ``evidence`` fed with its rows, kept under ``"_sums"`` until then)."""

    def __init__(self, kind: str, gap: float, finish=None, **fields):
        self.kind, self.gap, self.fields, self.finish = kind, gap, fields, finish
        self.events, self.open = [], None

    def feed(
        self,
        t: np.ndarray,
        flag: np.ndarray,
        value: np.ndarray,
        worst=np.min,
        evidence: dict | None = None,
    ) -> None:
        for k in np.flatnonzero(flag):
            tk, vk = float(t[k]), float(value[k])
            if self.open is not None and tk - self.open["t_end"] > self.gap:
                self._close_open()
            if self.open is None:
                self.open = {
                    "kind": self.kind,
                    **self.fields,
                    "t_start": tk,
                    "t_end": tk,
                    "value": vk,
                }
            else:
                self.open["t_end"] = tk
                self.open["value"] = float(worst([self.open["value"], vk]))
            if evidence is not None:
                sums = self.open.setdefault("_sums", {})
                for key, v in evidence.items():
                    sums[key] = sums.get(key, 0.0) + v[k]

    def _close_open(self) -> None:
        event = self.open
        if self.finish is not None:
            event = self.finish(event)
        event.pop("_sums", None)
        self.events.append(event)
        self.open = None

    def close(self) -> list:
        if self.open is not None:
            self._close_open()
        return self.events


SLACK_HINT = (
    "if cable {0} really went slack, plan with a higher tension_min (robot file) or "
    "--t-min; if not, the model's tensions are off: check the mass and the torques' "
    "units, or try --estimate payload or --estimate torque-bias"
)
REJECTED_HINT = (
    "isolated rejections are harmless (the gate kept the estimate); if they persist, "
    "check encoder {0}'s counts per revolution (encoder_ppr, encoder_mult) and its "
    "wiring, or widen the gate with --gate"
)
STUCK_HINT = (
    "check encoder {0}'s wiring and counter; with its cells left empty the observer "
    "runs on the other encoders"
)


def slack_events(robot: Robot, gap: float) -> list:
    """One :class:`EventTracker` of the ``"slack"`` warning per cable (runs closer than ``gap``
    s merge)."""
    return [
        EventTracker("slack", gap, cable=i + 1, hint=SLACK_HINT.format(i + 1))
        for i in range(robot.n)
    ]


def longest_event(tracker: EventTracker) -> float:
    """The longest event of a tracker so far, open or closed, s."""
    spans = [e["t_end"] - e["t_start"] for e in tracker.events]
    if tracker.open is not None:
        spans.append(tracker.open["t_end"] - tracker.open["t_start"])
    return max(spans, default=0.0)


def blind_run(read, used, carried: int, limit: int):
    """Consecutive rows with readings of which none was used (rows without readings neither
    count nor reset), carried over from the previous chunk: ``(count at the end, first row
    where the count reaches limit or None)``."""
    idx = np.flatnonzero(read)
    if idx.size == 0:
        return carried, None
    bad = ~used[idx]
    total = np.cumsum(bad)
    reset = np.maximum.accumulate(np.where(bad, 0, total))  # total at the last used row
    run = total - reset + np.where(reset == 0, carried, 0) * np.cumprod(bad)
    hit = np.flatnonzero(run >= limit)
    return int(run[-1]), (int(idx[hit[0]]) if hit.size else None)


def stuck_flags(readings, angles, tail, rows: int, moved):
    """Per row and encoder: the reading has not changed over the last ``rows`` rows while the
    estimated angle moved by ``moved`` (rad) or more. ``tail``: the previous chunk's last rows
    ``(readings, angles)``; returns ``(flags, new tail)``."""
    values = np.concatenate([tail[0], readings])
    est = np.concatenate([tail[1], angles])
    flags = np.zeros(readings.shape, dtype=bool)
    if len(values) >= rows:
        win = np.lib.stride_tricks.sliding_window_view(values, rows, axis=0)  # (T', ne, rows)
        same = np.all(win == win[..., :1], axis=-1) & np.isfinite(win[..., 0])
        span = np.lib.stride_tricks.sliding_window_view(est, rows, axis=0)
        travel = np.abs(span[..., -1] - span[..., 0]) >= moved
        hit = same & travel  # row (window end) k + rows - 1 of `values`
        ends = np.arange(rows - 1, len(values)) - len(tail[0])
        keep = ends >= 0
        flags[ends[keep]] = hit[keep]
    keep = rows - 1
    return flags, (values[len(values) - keep :], est[len(est) - keep :])
