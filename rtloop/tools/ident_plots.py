"""Figures of an identification experiment (matplotlib Figures, no pyplot: files, no display).

- :func:`plot_parameter_history`: the RLS estimates of Theta over time, one panel per
  parameter, like the paper's Fig. 4.
- :func:`plot_validation`: the measured angle against the identified model's simulation on the
  validation steps, with the fit, like the paper's Fig. 5.
- :func:`plot_identification`: both, for an :class:`rtloop.tools.ident_cli.IdentificationResult`:
  the one ``rtloop identify --plot DIR`` just computed, or one replayed from the run log of
  ``rtloop identify --log FILE`` by :func:`rtloop.tools.ident_cli.result_from_log` (how
  ``rtloop plot`` can draw them from a log).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from rtloop.tools.plots import save_figure


def plot_parameter_history(times: Sequence[float], history: np.ndarray, names: Sequence[str],
                           path: str | Path, title: str = "RLS parameter estimates") -> Path:
    """One panel per parameter of Theta against time (Fig. 4)."""
    history = np.asarray(history, dtype=float)
    n = history.shape[1]
    fig = Figure(figsize=(7.0, 1.6 * n + 1.0))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)
    for i, (ax, name) in enumerate(zip(axes[:, 0], names)):
        ax.plot(times, history[:, i], lw=1.2)
        ax.set_ylabel(name)
        ax.grid(True, alpha=0.3)
        ax.annotate(f"{history[-1, i]:.4g}", xy=(1.0, 0.5), xycoords="axes fraction",
                    xytext=(4, 0), textcoords="offset points", va="center", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_validation(times: Sequence[float], measured: Sequence[float],
                    simulated: Sequence[float], fit: float, path: str | Path,
                    title: str = "Validation: measured and simulated response") -> Path:
    """Measured angle and the model's simulation on the same input (Fig. 5)."""
    fig = Figure(figsize=(7.0, 3.5))
    ax = fig.subplots()
    ax.plot(times, measured, label="measured", lw=1.4)
    ax.plot(times, simulated, "--", label=f"identified model (fit {fit:.1f} %)", lw=1.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (rad)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_identification(result: Any, directory: str | Path) -> list[Path]:
    """Both figures of ``result`` into ``directory``: parameters.png, validation.png."""
    directory = Path(directory)
    s = result.settings
    return [
        plot_parameter_history(result.history_times, result.history, s.structure.names(),
                               directory / "parameters.png",
                               f"RLS estimates of Theta, {s.joint} (Ts = {s.sample_time:g} s)"),
        plot_validation(result.validation_times, result.validation_measured,
                        result.validation_simulated, result.fit, directory / "validation.png"),
    ]
