"""A run's flight as one PNG, after the sFly paper's Fig. 12: three stacked panels on a
shared time axis -- the motor commands, the position setpoint against ground truth, and
the attitude (roll, pitch, yaw) from the truth quaternions.

Drawn with matplotlib's object API on an Agg canvas: no pyplot, so no display is needed,
the process's matplotlib backend is left alone, and no figure is registered anywhere
(nothing to leak however many plots a process draws)."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from common.files import save_figure
from tools.recorder import VehicleRecord

FIGSIZE_IN = (10.0, 8.0)
DPI = 110

# tab10 without its red and grey, which are kept for `emphasise` (Fig. 12: failed motor
# grey, the yaw-controlling opposite motor red)
_MOTOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown",
                  "tab:cyan", "tab:olive", "tab:pink")
_AXIS_COLOURS = {"north": "tab:blue", "east": "tab:orange", "altitude": "tab:green"}
_ATT_COLOURS = {"roll": "tab:blue", "pitch": "tab:orange", "yaw": "tab:green"}
_LEGEND = dict(loc="upper left", bbox_to_anchor=(1.085, 1.0), borderaxespad=0.0,
               fontsize=8, frameon=False, handlelength=1.8)


def euler_zyx_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw in degrees (ZYX, body FRD to NED) from rows of Hamilton w, x, y, z
    quaternions; yaw unwrapped along the rows. Shape (n, 4) -> (n, 3)."""
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = q / np.where(norm > 0, norm, 1.0)
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.unwrap(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    return np.degrees(np.column_stack([roll, pitch, yaw]))


def _rows(rows: list, n_cols: int) -> np.ndarray:
    """A record's list of sample tuples as a 2-D float array ((0, n_cols) when empty)."""
    return np.array(rows, dtype=float).reshape(len(rows), -1) if len(rows) else np.empty((0, n_cols))


def _no_data(ax) -> None:
    ax.text(0.5, 0.5, "no data", transform=ax.transAxes, ha="center", va="center", fontsize=12,
            color="0.4", zorder=10, bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.7"))


_EVENT_FONT_PT = 7.5


def _event_clusters(events: Sequence[tuple[float, str]], t_lo: float, t_hi: float,
                    axes_width_pt: float) -> list[tuple[float, str, bool]]:
    """(time, label, fits to the right) per cluster: events whose labels would run into the
    previous label (width estimated from its length) share one label "a, b" at the first
    one's time; a label that would run past the right edge goes left of its line."""
    pt_per_s = axes_width_pt / max(t_hi - t_lo, 1e-9)
    clusters: list[tuple[float, list[str], float]] = []        # t, labels, label end in s
    for t, label in sorted(((float(t), str(lab)) for t, lab in events), key=lambda e: e[0]):
        if clusters and t <= clusters[-1][2]:
            t0, labels, _ = clusters[-1]
            labels.append(label)
        else:
            t0, labels = t, [label]
            clusters.append((t0, labels, 0.0))
        width_s = (4 + 0.6 * _EVENT_FONT_PT * len(", ".join(labels))) / pt_per_s
        clusters[-1] = (t0, labels, t0 + width_s)
    return [(t0, ", ".join(labels), end <= t_hi) for t0, labels, end in clusters]


def _draw_events(ax, events, clusters) -> None:
    """Dashed lines inside the panel; labels in the strip just above it, clear of the data."""
    for t, _ in events:
        ax.axvline(float(t), color="0.25", linestyle="--", linewidth=0.9, zorder=1)
    for t, label, fits_right in clusters:
        ax.annotate(label, xy=(t, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(2 if fits_right else -2, 1.5), textcoords="offset points",
                    ha="left" if fits_right else "right", va="bottom", fontsize=_EVENT_FONT_PT,
                    color="0.15", annotation_clip=False)


def plot_flight(record: VehicleRecord, path: Path, *, events: Sequence[tuple[float, str]] = (),
                title: str = "", emphasise: Mapping[int, str] | None = None) -> Path:
    """Write the flight of `record` as a PNG at `path` (parent folders are made) and return it.

    Panels, top to bottom: motor commands (M1..Mn, normalised [-1, 1]); north, east and
    altitude (= -down) setpoint (dashed, NaN samples leave gaps) against truth (solid);
    roll and pitch (left axis) and unwrapped yaw (right axis), in degrees.
    `events` are (time s, short label) pairs, drawn as dashed vertical lines on every panel.
    `emphasise` maps 1-based motor indices to colours, drawn thicker and on top, e.g.
    {1: "grey", 4: "red"} for a failed motor and the opposite one controlling yaw.
    Panels without samples say "no data"; the PNG is always FIGSIZE_IN x DPI pixels."""
    path = Path(path)
    truth = _rows(record.truth, 8)
    motors = _rows(record.motors, 1 + record.n_motors)
    sp = _rows(record.setpoints, 4)
    emphasise = dict(emphasise or {})
    n_motors = max(record.n_motors, motors.shape[1] - 1)
    bad = [i for i in emphasise if not 1 <= int(i) <= n_motors]
    if bad:
        raise ValueError(f"emphasise: motor index {bad} not in 1..{n_motors} (1-based)")

    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI)
    FigureCanvasAgg(fig)
    ax_m, ax_p, ax_a = fig.subplots(3, 1, sharex=True)

    # ---- motor commands
    if len(motors):
        t = motors[:, 0]
        for i in range(motors.shape[1] - 1):
            colour = emphasise.get(i + 1)
            if colour is None:
                ax_m.plot(t, motors[:, 1 + i], color=_MOTOR_COLOURS[i % len(_MOTOR_COLOURS)],
                          linewidth=1.0, alpha=0.9 if emphasise else 1.0, label=f"M{i + 1}", zorder=2)
            else:
                ax_m.plot(t, motors[:, 1 + i], color=colour, linewidth=1.7, label=f"M{i + 1}", zorder=3)
        ax_m.legend(**_LEGEND)
    else:
        _no_data(ax_m)
    ax_m.axhline(0.0, color="black", linewidth=0.8, zorder=1.5)
    ax_m.set_ylim(-1.05, 1.05)
    ax_m.set_ylabel("motor command\n(normalised, -1..1)")

    # ---- position: setpoint vs truth (altitude = -down)
    if len(truth) or len(sp):
        sign = {"north": 1.0, "east": 1.0, "altitude": -1.0}
        for col, (name, colour) in enumerate(_AXIS_COLOURS.items(), start=1):
            if len(truth):
                ax_p.plot(truth[:, 0], sign[name] * truth[:, col], color=colour, linewidth=1.2,
                          label=name, zorder=2)
            if len(sp):
                ax_p.plot(sp[:, 0], sign[name] * sp[:, col], color=colour, linewidth=1.2,
                          linestyle="--", drawstyle="steps-post", zorder=3,
                          label=None if len(truth) else name)
        handles, labels = ax_p.get_legend_handles_labels()
        handles += [Line2D([], [], color="black", linewidth=1.2),
                    Line2D([], [], color="black", linewidth=1.2, linestyle="--")]
        labels += ["truth", "setpoint"]
        ax_p.legend(handles, labels, **_LEGEND)
    else:
        _no_data(ax_p)
    ax_p.set_ylabel("position [m]\n(local NED, alt = -down)")

    # ---- attitude: roll and pitch left, yaw on its own right axis (its range is unrelated)
    ax_y = ax_a.twinx()
    if len(truth):
        att = euler_zyx_deg(truth[:, 4:8])
        t = truth[:, 0]
        ax_a.plot(t, att[:, 0], color=_ATT_COLOURS["roll"], linewidth=1.1, label="roll")
        ax_a.plot(t, att[:, 1], color=_ATT_COLOURS["pitch"], linewidth=1.1, label="pitch")
        ax_y.plot(t, att[:, 2], color=_ATT_COLOURS["yaw"], linewidth=1.1, label="yaw (right axis)")
        lo, hi = np.nanmin(att[:, 2]), np.nanmax(att[:, 2])
        if hi - lo < 10.0:                      # keep a near-constant yaw from looking like noise
            mid = 0.5 * (hi + lo)
            ax_y.set_ylim(mid - 5.0, mid + 5.0)
        h1, l1 = ax_a.get_legend_handles_labels()
        h2, l2 = ax_y.get_legend_handles_labels()
        ax_a.legend(h1 + h2, l1 + l2, **_LEGEND)
        ax_a.axhline(0.0, color="0.6", linewidth=0.6, zorder=1)
    else:
        _no_data(ax_a)
    ax_a.set_ylabel("attitude (ZYX Euler)\nroll, pitch [deg]")
    ax_y.set_ylabel("yaw [deg]", color=_ATT_COLOURS["yaw"])
    ax_y.tick_params(axis="y", colors=_ATT_COLOURS["yaw"])
    ax_a.set_xlabel("time [s]")

    # ---- shared time range and events
    times = [a[:, 0] for a in (motors, truth, sp) if len(a)]
    times += [np.array([float(t) for t, _ in events])] if len(events) else []
    if times:
        all_t = np.concatenate(times)
        t0, t1 = float(np.min(all_t)), float(np.max(all_t))
        if t1 <= t0:
            t0, t1 = t0 - 0.5, t1 + 0.5
        ax_m.set_xlim(t0, t1)
    lo, hi = ax_m.get_xlim()
    clusters = _event_clusters(events, lo, hi, 0.8 * FIGSIZE_IN[0] * 72)   # ~axes width after layout
    for ax in (ax_m, ax_p, ax_a):
        ax.grid(True, linewidth=0.4, alpha=0.5)
        _draw_events(ax, events, clusters)

    fig.suptitle(title or f"vehicle {record.sysid}", fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=DPI)
    fig.clear()
    return path


def plot_tracking(path: Path, node, truth: np.ndarray, results: Mapping | None = None) -> Path:
    """Reference against ground truth while the companion followed it (paper Fig. 11): the
    path seen from above, north / east / altitude over time, the error norm, and the commanded
    tilt with the steps the fallback flew marked. `node` is a companion OffboardControlNode."""
    path = Path(path)
    fig = Figure(figsize=(11.0, 8.0), dpi=DPI)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.4))
    ax_xy = fig.add_subplot(gs[:, 0])
    ax_p = fig.add_subplot(gs[0, 1])
    ax_e = fig.add_subplot(gs[1, 1], sharex=ax_p)
    ax_t = fig.add_subplot(gs[2, 1], sharex=ax_p)
    rows = node.rows
    if not rows or not len(truth):
        for ax in (ax_xy, ax_p, ax_e, ax_t):
            _no_data(ax)
    else:
        t, ref, _ = node.reference_rows()
        win = (truth[:, 0] >= t[0]) & (truth[:, 0] <= t[-1])
        tt, pt = truth[win, 0], truth[win, 1:4]
        ax_xy.plot(ref[:, 1], ref[:, 0], "--", color="black", lw=1.2, label="reference")
        ax_xy.plot(pt[:, 1], pt[:, 0], color="tab:blue", lw=1.0, label="ground truth")
        ax_xy.set_xlabel("east (m)")
        ax_xy.set_ylabel("north (m)")
        ax_xy.set_aspect("equal", adjustable="datalim")
        ax_xy.legend(fontsize=8, frameon=False)
        ax_xy.grid(True, alpha=0.3)
        for i, (name, sign) in enumerate((("north", 1), ("east", 1), ("altitude", -1))):
            c = _AXIS_COLOURS[name]
            ax_p.plot(t, sign * ref[:, i], "--", color=c, lw=1.0)
            ax_p.plot(tt, sign * pt[:, i], color=c, lw=1.0, label=name)
        ax_p.set_ylabel("position (m)")
        ax_p.legend(**_LEGEND)
        p_true = np.column_stack([np.interp(t, truth[:, 0], truth[:, 1 + i]) for i in range(3)])
        err = np.linalg.norm(p_true - ref, axis=1)
        ax_e.plot(t, 100 * err, color="tab:red", lw=1.0)
        ax_e.set_ylabel("|error| (cm)")
        tilt = np.degrees([r.command.tilt_rad for r in rows])
        ax_t.plot(t, tilt, color="tab:purple", lw=1.0, label="tilt command")
        fb = np.array([r.source == "PID" for r in rows])
        if fb.any() and not fb.all():
            ax_t.plot(t[fb], tilt[fb], ".", color="tab:grey", ms=3, label="PID fallback")
        ax_t.set_ylabel("tilt (deg)")
        ax_t.set_xlabel("time (s)")
        ax_t.legend(**_LEGEND)
        for ax in (ax_p, ax_e, ax_t):
            ax.grid(True, alpha=0.3)
    if results and "rms_error_m" in results:
        title = (f"{results.get('controller', '')} on {results.get('trajectory', '')}: RMS "
                 f"{100 * results['rms_error_m']:.1f} cm, max {100 * results['max_error_m']:.1f} cm")
        if "solve_median_ms" in results:
            title += f"; solver median {results['solve_median_ms']:.2f} ms, p99 {results['solve_p99_ms']:.2f} ms"
        title += f"; fallback {results.get('fallback_switches', 0)}"
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path)
    return path


def plot_vision_navigation(folder: Path, node, truth: np.ndarray, results: Mapping | None = None) -> list[Path]:
    """The vision-only flight as the paper shows it: `estimate_axes.png` (Fig. 13: the filter's
    position estimate against ground truth per axis, and the error), `scale.png` (Fig. 14: the
    visual scale estimate with its 3-sigma band against the VO's true scale over sliding windows)
    and `top_view.png` (Fig. 15: both paths seen from above). `node` is a companion
    VisionNavNode; `truth` rows (t, p, q_wxyz)."""
    from tools.vision_flight import _interp_truth, estimate_array, scale_truth
    folder = Path(folder)
    est = estimate_array(node)
    nav = (results or {}).get("navigation", {})
    out = []
    # Fig. 13
    fig = Figure(figsize=(10.0, 8.0), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(4, 1, i + 1) for i in range(4)]
    for ax in axes[1:]:
        ax.sharex(axes[0])
    if len(est) and len(truth):
        t = est[:, 0]
        win = (truth[:, 0] >= t[0] - 1.0) & (truth[:, 0] <= t[-1])
        for i, (name, sign) in enumerate((("north", 1), ("east", 1), ("altitude", -1))):
            ax = axes[i]
            ax.plot(truth[win, 0], sign * truth[win, 1 + i], color="black", lw=1.0, label="ground truth")
            ax.plot(t, sign * est[:, 1 + i], "--", color=_AXIS_COLOURS[name], lw=1.2, label="vision estimate")
            ax.set_ylabel(f"{name} (m)")
            ax.legend(fontsize=8, frameon=False, loc="upper left")
            ax.grid(True, alpha=0.3)
        err = est[:, 1:4] - _interp_truth(truth, t)
        axes[3].plot(t, np.linalg.norm(err, axis=1), color="tab:red", lw=1.0, label="|error|")
        axes[3].plot(t, np.linalg.norm(err[:, :2], axis=1), color="tab:purple", lw=0.8, label="horizontal")
        axes[3].set_ylabel("error (m)")
        axes[3].legend(fontsize=8, frameon=False, loc="upper left")
        axes[3].grid(True, alpha=0.3)
    else:
        for ax in axes:
            _no_data(ax)
    axes[3].set_xlabel("time (s)")
    title = "vision-only flight: estimate against ground truth (paper Fig. 13)"
    if "ate_rmse_m" in nav:
        title += f"\nRMS ATE {nav['ate_rmse_m']:.3f} m, final drift {nav['final_drift_m']:.3f} m"
    fig.suptitle(title, fontsize=10)
    p = folder / "estimate_axes.png"
    save_figure(fig, p)
    out.append(p)
    # Fig. 14
    fig = Figure(figsize=(10.0, 4.5), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    sc = np.array(node.scale_rows, dtype=float).reshape(-1, 3)
    lam = scale_truth(node, truth)
    if len(sc):
        ax.fill_between(sc[:, 0], sc[:, 1] - 3 * sc[:, 2], sc[:, 1] + 3 * sc[:, 2], color="tab:blue", alpha=0.2,
                        lw=0, label="3 sigma")
        ax.plot(sc[:, 0], sc[:, 1], color="tab:blue", lw=1.2, label="EKF scale estimate")
        if len(lam):
            ax.plot(lam[:, 0], lam[:, 1], "o-", color="black", ms=3, lw=0.8, label="VO scale (truth, 10 s windows)")
        lo, hi = np.percentile(sc[:, 1], [1, 99])
        pad = max(0.05, 0.3 * (hi - lo))
        ax.set_ylim(lo - pad, hi + pad)
        ax.legend(fontsize=8, frameon=False)
    else:
        _no_data(ax)
    title = "visual scale (paper Fig. 14)"
    if "scale_error_final_pct" in nav:
        title += f": final error {nav['scale_error_final_pct']:+.2f} %"
    out.append(_save(fig, ax, "time (s)", "scale (VO units per m)", title, folder / "scale.png"))
    # Fig. 15
    fig = Figure(figsize=(8.0, 8.0), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if len(est) and len(truth):
        win = (truth[:, 0] >= est[0, 0]) & (truth[:, 0] <= est[-1, 0])
        ax.plot(truth[win, 2], truth[win, 1], color="black", lw=1.0, label="ground truth")
        ax.plot(est[:, 2], est[:, 1], "--", color="tab:blue", lw=1.0, label="vision estimate")
        ax.plot(truth[win, 2][:1], truth[win, 1][:1], "o", color="tab:green", label="start")
        ax.plot(truth[win, 2][-1:], truth[win, 1][-1:], "s", color="tab:red", label="end")
        ax.legend(fontsize=8, frameon=False)
        ax.set_aspect("equal", adjustable="datalim")
    else:
        _no_data(ax)
    title = "top view (paper Fig. 15)"
    if "path_length_m" in nav:
        title += f": {nav['path_length_m']:.0f} m, final drift {nav['final_drift_m']:.2f} m"
    out.append(_save(fig, ax, "east (m)", "north (m)", title, folder / "top_view.png"))
    return out


def _save(fig, ax, xlabel: str, ylabel: str, title: str, path: Path) -> Path:
    """Label, grid and title a one-axes figure, and write it."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.set_title(title, fontsize=10)
    save_figure(fig, path)
    return path
