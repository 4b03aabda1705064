"""``swarmd log plot``: PNG figures in the style of the thesis's chapter 4 (headless matplotlib).

Figures, with time in seconds from the mission start on the first file's clock:

- ``positions_<drone>.png``: x, y and z over time, the vehicle against its reference (the
  setpoint, i.e. the virtual target p_d(gamma)), as the thesis's "target following" figures;
- ``paths.png``: the 2D paths of all drones, flown and planned;
- ``gamma.png``: gamma of every drone over time;
- ``coordination_error.png``: max |gamma_i - gamma_j| over the drones present;
- ``links.png``: message age (mean and max per second) and loss per second, per link;
- ``tick_lateness.png``: the largest tick lateness per 0.1 s, per drone.

matplotlib is the ``plot`` extra (``pip install 'swarmd[plot]'``); without it
:func:`plot_files` raises an error that says so. Figures are drawn on ``matplotlib.figure.Figure``
objects with the Agg canvas, never through pyplot's global state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from swarmd.analysis.basic import coordination_error
from swarmd.analysis.digest import LINK_BIN_S, Digest
from swarmd.analysis.merge import estimate_offsets
from swarmd.analysis.summary import load_digests, mission_times
from swarmd.errors import SwarmdError

__all__ = ["MISSING_MATPLOTLIB", "plot_digests", "plot_files"]

MISSING_MATPLOTLIB = ("plotting needs matplotlib, which is the 'plot' extra: "
                      "pip install 'swarmd[plot]'")
DPI = 110


def _figure(rows: int = 1, height: float = 3.2) -> tuple[Any, Any]:
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise SwarmdError(MISSING_MATPLOTLIB) from exc
    fig = Figure(figsize=(8.0, height * rows), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def _save(fig: Any, path: Path, written: list[Path]) -> None:
    fig.savefig(path)
    written.append(path)


def plot_files(paths: Sequence[str | Path], out: str | Path, *, align: bool | None = None,
               jobs: int | None = None) -> list[Path]:
    """Read the files once and write every figure into ``out``; returns the PNG paths."""
    try:
        import matplotlib  # noqa: F401 -- fail before the reading, not after it
    except ImportError as exc:
        raise SwarmdError(MISSING_MATPLOTLIB) from exc
    return plot_digests(load_digests(paths, series=True, jobs=jobs), out, align=align)


def plot_digests(digests: Sequence[Digest], out: str | Path, *,
                 align: bool | None = None) -> list[Path]:
    """Write the figures for digests read with ``series=True``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    co = estimate_offsets(digests, apply=align)
    start, _, _ = mission_times(digests, co)
    firsts = [d.first_s - co.shift(d.drone) for d in digests if d.first_s is not None]
    t0 = start if start is not None else (min(firsts) if firsts else 0.0)
    written: list[Path] = []

    def tt(d: Digest, ts: Sequence[float]) -> list[float]:
        s = co.shift(d.drone) + t0
        return [t - s for t in ts]

    # positions per axis, vehicle against reference
    for d in digests:
        fig, axes = _figure(3, 2.2)
        pt, px, py, pz = d.pose_series
        rt, rx, ry, rz = d.ref_series
        for ax, name, p, r in zip(axes, "xyz", (px, py, pz), (rx, ry, rz), strict=True):
            ax.plot(tt(d, rt), list(r), "--", color="tab:orange", lw=1.2, label="reference")
            ax.plot(tt(d, pt), list(p), color="tab:blue", lw=1.0, label="vehicle")
            ax.set_ylabel(f"{name} [m]")
            ax.grid(True, alpha=0.3)
        axes[0].legend(loc="upper right", fontsize="small")
        axes[0].set_title(f"Target following {d.drone}")
        axes[-1].set_xlabel("time [s]")
        _save(fig, out / f"positions_{_safe(d.drone)}.png", written)

    # 2D paths
    fig, (ax,) = _figure(1, 6.0)
    for k, d in enumerate(digests):
        colour = f"C{k % 10}"
        ax.plot(list(d.ref_series[1]), list(d.ref_series[2]), "--", color=colour, lw=1.0,
                alpha=0.6)
        ax.plot(list(d.pose_series[1]), list(d.pose_series[2]), color=colour, lw=1.2,
                label=d.drone)
        if d.pose_series[1]:
            ax.plot([d.pose_series[1][0]], [d.pose_series[2][0]], "o", color=colour)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Paths (solid: flown, dashed: reference, dot: start)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    _save(fig, out / "paths.png", written)

    # gamma
    fig, (ax,) = _figure(1, 4.0)
    for d in digests:
        ax.plot(tt(d, d.gamma_t), list(d.gamma_v), lw=1.2, label=d.drone)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("gamma [s]")
    ax.set_title("Virtual time")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    _save(fig, out / "gamma.png", written)

    # coordination error
    series = {d.drone: ([t - co.shift(d.drone) for t in d.gamma_t], list(d.gamma_v))
              for d in digests}
    coord = coordination_error(series, t0)
    fig, (ax,) = _figure(1, 3.5)
    ax.plot(coord["times"], coord["errors"], color="tab:red", lw=1.2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("max |gamma_i - gamma_j| [s]")
    ax.set_title(f"Coordination error (max {coord['max_coordination_error_s']:.3f} s)")
    ax.grid(True, alpha=0.3)
    _save(fig, out / "coordination_error.png", written)

    # link quality
    fig, axes = _figure(2, 3.0)
    for d in digests:
        base = d.bin_origin_s - co.shift(d.drone) - t0
        for sender, link in sorted(d.links.items()):
            ks = sorted(link.bins)
            ts = [base + (k + 0.5) * LINK_BIN_S for k in ks]
            bins = [link.bins[k] for k in ks]
            off = co.shift(d.drone) - co.shift(sender)
            mean = [(b[2] / b[0] - off) * 1e3 if b[0] else math.nan for b in bins]
            mx = [(b[3] - off) * 1e3 if math.isfinite(b[3]) else math.nan for b in bins]
            loss = [100.0 * b[1] / (b[0] + b[1]) if b[0] + b[1] else math.nan for b in bins]
            (line,) = axes[0].plot(ts, mean, lw=1.0, label=f"{sender} -> {d.drone}")
            axes[0].plot(ts, mx, ":", lw=0.8, color=line.get_color())
            axes[1].plot(ts, loss, lw=1.0, color=line.get_color())
    axes[0].set_ylabel("age [ms]")
    axes[0].set_title("Link quality per second (solid: mean age, dotted: max)")
    axes[1].set_ylabel("loss [%]")
    axes[1].set_ylim(bottom=0.0)
    axes[1].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    if any(d.links for d in digests):
        axes[0].legend(fontsize="small", ncol=2)
    _save(fig, out / "links.png", written)

    # tick lateness
    fig, (ax,) = _figure(1, 3.5)
    for d in digests:
        ax.plot(tt(d, d.late_t), [v * 1e3 for v in d.late_v], lw=0.8, label=d.drone)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("lateness [ms]")
    ax.set_title("Tick lateness (max per 0.1 s)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    _save(fig, out / "tick_lateness.png", written)
    return written


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "drone"
