"""``rtloop plot``: a run log as the paper's figures, as PNG files (matplotlib, Agg).

Per joint, laid out like Figs. 7-11 (experiment 1) and 12-16 (experiment 2):

- ``<joint>_response.png``: desired and actual response, the reference nu_d, the reference
  model's yd and the measured position q (Figs. 7, 12);
- ``<joint>_error.png``: the tracking error xi = q - yd (Figs. 8, 13);
- ``<joint>_voltage.png``: the applied voltage with the +-Vmax lines of (9) (Figs. 9, 14);
- ``<joint>_nu_aleph.png``: the improved trajectory nu of (50) and the auxiliary input aleph
  (Figs. 10, 15);
- ``<joint>_adaptive.png``: the adaptive parameters mu_j and mu0 of (41) (Figs. 11, 16), when
  the controller has them.

Several logs give also ``compare_<joint>.png``: response, tracking error and voltage of every
run on one figure (e.g. with and without the RAC, Figs. 7-9). The figures are built on
:class:`matplotlib.figure.Figure` directly (no pyplot state), so this works without a display
and from any thread.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from rtloop.runner.runlog import RunLog, read_log
from rtloop.settings.interfaces import INTERFACES


def joints_of(log: RunLog) -> list[str]:
    """The joint names of a log, in column order."""
    names = [c.partition(".")[0] for c in log.columns if "." in c]
    return list(dict.fromkeys(names))


def command_of(log: RunLog, joint: str) -> tuple[str, str]:
    """The joint's command interface and its unit, as the run validated them (a log of a
    voltage rig, or written before the header kept them: voltage, V)."""
    settings = log.header.get("settings")
    joints = settings.get("joints") if isinstance(settings, dict) else None
    validated = joints.get(joint) if isinstance(joints, dict) else None
    actuator = validated.get("actuator") if isinstance(validated, dict) else None
    command = actuator.get("command") if isinstance(actuator, dict) else None
    interface = INTERFACES.get(command) if isinstance(command, str) else None
    return (interface.name, interface.unit) if interface else ("voltage", "V")


def vmax_of(log: RunLog, joint: str) -> float | None:
    """The joint's voltage limit as the run validated it (the header's ``settings``), or its
    actuator's bound for another command interface; for a log written before the header kept
    them, the config's explicit ``vmax``; None if unknown."""
    settings = log.header.get("settings")
    joints = settings.get("joints") if isinstance(settings, dict) else None
    validated = joints.get(joint) if isinstance(joints, dict) else None
    value = validated.get("vmax") if isinstance(validated, dict) else None
    if command_of(log, joint)[0] != "voltage" and isinstance(validated, dict):
        value = validated["actuator"].get("max")
    if value is None:
        config = log.header.get("config")
        joints = config.get("joints") if isinstance(config, dict) else None
        table = joints.get(joint) if isinstance(joints, dict) else None
        value = table.get("vmax") if isinstance(table, dict) else None
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
        else None


def label_of(log: RunLog, path: str | Path) -> str:
    """A legend label: the log's config name and its first joint's controller kind."""
    stem = Path(str(log.header.get("config_file") or path)).stem
    config: Any = log.header.get("config")
    try:
        kind = next(iter(config["joints"].values()))["controller"]["kind"]
    except (TypeError, KeyError, AttributeError, StopIteration):
        return stem
    return f"{stem} ({kind})"


def _has(log: RunLog, name: str) -> bool:
    return name in log.columns


def _tracking_error(log: RunLog, joint: str) -> np.ndarray:
    return log.column(f"{joint}.position") - log.column(f"{joint}.desired")


def _finish(fig: Figure, title: str) -> Figure:
    fig.suptitle(title)
    for ax in fig.axes:
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    return fig


def _voltage_axes(ax, t: np.ndarray, voltage: np.ndarray, vmax: float | None,
                  label: str | None = None, unit: str = "V") -> None:
    ax.plot(t, voltage, lw=1, label=label)
    if vmax is not None:
        for v in (vmax, -vmax):
            ax.axhline(v, color="tab:red", ls="--", lw=1)
        ax.set_ylim(-1.25 * vmax, 1.25 * vmax)
    ax.set_ylabel("V (V)" if unit == "V" else unit)


def joint_figures(log: RunLog, joint: str, title: str = "") -> dict[str, Figure]:
    """The paper's figures of one joint of ``log``, by name (``response``, ``error``, ...)."""
    t = log.column("t")
    col = lambda s: log.column(f"{joint}.{s}")  # noqa: E731
    head = f"{title}: " if title else ""
    figures: dict[str, Figure] = {}

    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    ax.plot(t, col("reference"), ":", color="gray", label="reference nu_d")
    ax.plot(t, col("desired"), "--", label="desired yd")
    ax.plot(t, col("position"), lw=1, label="actual q")
    ax.set_title("Desired and actual response")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("q (rad)")
    figures["response"] = _finish(fig, f"{head}{joint}")

    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    ax.plot(t, _tracking_error(log, joint), lw=1, label="xi = q - yd")
    ax.set_title("Tracking error")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("xi (rad)")
    figures["error"] = _finish(fig, f"{head}{joint}")

    fig = Figure(figsize=(8, 4.5))
    ax = fig.add_subplot()
    vmax = vmax_of(log, joint)
    command, unit = command_of(log, joint)  # the columns are named after it
    _voltage_axes(ax, t, col(f"{command}_applied"), vmax, f"applied {unit}", unit)
    ax.set_title(f"Applied {command}" + (f" (+-{vmax:g} {unit})" if vmax else ""))
    ax.set_xlabel("t (s)")
    figures["voltage"] = _finish(fig, f"{head}{joint}")

    if _has(log, f"{joint}.nu") and _has(log, f"{joint}.aleph"):
        fig = Figure(figsize=(8, 6))
        top, bottom = fig.subplots(2, 1, sharex=True)
        top.plot(t, col("reference"), ":", color="gray", label="reference nu_d")
        top.plot(t, col("nu"), lw=1, label="nu = nu_d + aleph")
        top.set_title("Improved trajectory nu")
        top.set_ylabel("nu (rad)")
        bottom.plot(t, col("aleph"), lw=1, label="aleph")
        bottom.set_title("Auxiliary input aleph")
        bottom.set_ylabel("aleph (rad)")
        bottom.set_xlabel("t (s)")
        figures["nu_aleph"] = _finish(fig, f"{head}{joint}")

    gains = [c.partition(".")[2] for c in log.columns
             if c.startswith(f"{joint}.mu")]
    if gains:
        fig = Figure(figsize=(8, 2.2 * len(gains) + 1))
        axes = fig.subplots(len(gains), 1, sharex=True, squeeze=False)[:, 0]
        for ax, name in zip(axes, gains):
            ax.plot(t, col(name), lw=1)
            ax.set_title(f"Adaptive parameter {name}")
            ax.set_ylabel(name)
        axes[-1].set_xlabel("t (s)")
        figures["adaptive"] = _finish(fig, f"{head}{joint}")
    return figures


def compare_figure(logs: Sequence[RunLog], labels: Sequence[str], joint: str) -> Figure:
    """Response, tracking error and applied voltage of several runs of ``joint``, overlaid."""
    fig = Figure(figsize=(9, 9))
    response, error, voltage = fig.subplots(3, 1, sharex=True)
    first = logs[0]
    response.plot(first.column("t"), first.column(f"{joint}.desired"), "--", color="gray",
                  label=f"desired yd ({labels[0]})")
    for log, label in zip(logs, labels):
        t = log.column("t")
        response.plot(t, log.column(f"{joint}.position"), lw=1, label=label)
        error.plot(t, _tracking_error(log, joint), lw=1, label=label)
        voltage.plot(t, log.column(f"{joint}.{command_of(log, joint)[0]}_applied"), lw=1,
                     label=label)
    vmax = vmax_of(first, joint)
    if vmax is not None:
        for v in (vmax, -vmax):
            voltage.axhline(v, color="tab:red", ls="--", lw=1)
        voltage.set_ylim(-1.25 * vmax, 1.25 * vmax)
    response.set_title("Desired and actual response")
    response.set_ylabel("q (rad)")
    error.set_title("Tracking error")
    error.set_ylabel("xi (rad)")
    voltage.set_title("Applied voltage")
    voltage.set_ylabel("V (V)")
    voltage.set_xlabel("t (s)")
    return _finish(fig, f"{joint}: " + " vs ".join(labels))


def plot_logs(paths: Sequence[str | Path], out: str | Path | None = None) -> list[Path]:
    """Write the figures of each log (and, for several, the comparison); returns the files.

    ``out`` defaults to a directory named after the (first) log, beside it.
    """
    logs = [read_log(p) for p in paths]
    first = Path(paths[0])
    several = len(logs) > 1
    base = Path(out) if out else first.with_suffix("") if not several \
        else first.parent / f"{first.stem}-compare"
    base.mkdir(parents=True, exist_ok=True)
    written = []
    for path, log in zip(paths, logs):
        if len(log.data) == 0:
            continue
        prefix = f"{Path(path).stem}_" if several else ""
        for joint in joints_of(log):
            for name, fig in joint_figures(log, joint, Path(path).stem).items():
                written.append(save_figure(fig, base / f"{prefix}{joint}_{name}.png"))
    if several:
        labels = _unique([label_of(log, p) for log, p in zip(logs, paths)],
                         [Path(p).stem for p in paths])
        shared = [j for j in joints_of(logs[0]) if all(j in joints_of(g) for g in logs[1:])]
        for joint in shared:
            written.append(save_figure(compare_figure(logs, labels, joint),
                                 base / f"compare_{joint}.png"))
    return written


def _unique(labels: list[str], fallbacks: list[str]) -> list[str]:
    return labels if len(set(labels)) == len(labels) else fallbacks


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as PNG (its directory made if need be). A bare Figure, no pyplot: nothing
    to close, no backend chosen for the whole process."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path
