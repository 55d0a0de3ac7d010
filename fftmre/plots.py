"""Figures a user of MRE homogenization looks at (matplotlib, drawn off-screen with the Agg canvas).

Every function takes plain arrays and returns a matplotlib ``Figure`` (or draws into ``ax``), so
they work on results from Python, from HDF5 files or from measurements alike:

- :func:`stress_stretch`  stress-stretch curves, one per rate / file
- :func:`stress_time`, :func:`stretch_time`  histories with the load steps (ramp, hold) marked
- :func:`magnetization`  normalized magnetization histories (e.g. during shear cycles)
- :func:`shear_loop`  shear stress-strain (hysteresis) loops
- :func:`slice_map`  a slice of a local field (e.g. b3, P33, J) with the particle outlines
- :func:`ensemble_band`  mean of realisations with a scatter band

:func:`plot_file` draws the standard set for one result file, :func:`compare_files` overlays the
stress-stretch curves of several (``fftmre plot a.h5 b.h5``). Nothing here touches pyplot's global
state, so importing this module never changes a notebook's backend.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["figure", "save", "mark_steps", "stress_stretch", "stress_time", "stretch_time", "time_history",
           "magnetization", "shear_loop", "slice_map", "ensemble_band", "plot_file", "compare_files",
           "main_component"]

COMP = ("1", "2", "3")


def figure(nrows=1, ncols=1, size=(5.6, 4.0)):
    """A Figure on an Agg canvas with a grid of axes; returns (fig, axes) (axes squeezed)."""
    fig = Figure(figsize=(size[0] * ncols, size[1] * nrows), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=True)
    return fig, axes


def save(fig, path, dpi=130):
    """Write the figure (PNG, PDF, SVG by suffix); returns the path."""
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    return path


def _ax(ax, size=(5.6, 4.0)):
    if ax is not None:
        return ax.figure, ax
    fig, ax = figure(size=size)
    return fig, ax


def mark_steps(ax, steps, *, labels=True):
    """Shade every other load step and label it ("ramp", "hold", ...).

    steps : iterable of dicts with t_start, t_end and optionally label (as in a result's schedule)
    or of (t_start, t_end, label) tuples. Consecutive steps with the same label are merged.
    """
    spans = []
    for s in steps or ():
        if isinstance(s, dict):
            t0, t1, lab = s["t_start"], s["t_end"], s.get("label") or f"step {s.get('step', '')}".strip()
        else:
            t0, t1, lab = s
        if spans and spans[-1][2] == lab and abs(spans[-1][1] - t0) <= 1e-12 * max(1.0, abs(t0)):
            spans[-1][1] = t1
        else:
            spans.append([t0, t1, lab])
    log = ax.get_xscale() == "log"
    lo, hi = ax.get_xlim()
    for i, (t0, t1, lab) in enumerate(spans):
        if log:
            t0 = max(t0, lo)
        if i % 2 == 0:
            ax.axvspan(t0, t1, color="0.92", zorder=0, lw=0)
        if i > 0:
            ax.axvline(t0, color="0.6", lw=0.8, ls=":", zorder=1)
        if log:
            mid, width = np.sqrt(t0 * t1), np.log(t1 / t0) / np.log(hi / lo)
        else:
            mid, width = 0.5 * (t0 + t1), (t1 - t0) / (hi - lo)
        if labels and lab and width > 0.06:
            ax.text(mid, 1.0, lab, transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=8,
                    color="0.35")
    ax.set_xlim(lo, hi)
    return ax


def stress_stretch(curves, *, component=(2, 2), scale=1e-3, unit="kPa", ax=None, title=None):
    """Stress-stretch curves, e.g. one per strain rate.

    curves : iterable of (label, stretch, stress) with stress in Pa (or of (label, F, P) histories
    with shapes (n, 3, 3), from which ``component`` is taken).
    """
    fig, ax = _ax(ax)
    i, j = component
    for label, x, y in curves:
        x, y = np.asarray(x), np.asarray(y)
        if x.ndim == 3:
            x = x[:, i, j]
        if y.ndim == 3:
            y = y[:, i, j]
        ax.plot(x, y * scale, marker="o", ms=2.5, lw=1.4, label=label)
    ax.set_xlabel(f"stretch F{COMP[i]}{COMP[j]} [-]")
    ax.set_ylabel(f"nominal stress P{COMP[i]}{COMP[j]} [{unit}]")
    ax.grid(alpha=0.3)
    if any(lab for lab, *_ in curves):
        ax.legend(frameon=False, fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    return fig


def time_history(time, values, *, steps=None, ylabel="", label=None, ax=None, scale=1.0, logx=False, **kw):
    """A quantity versus time with the load steps marked."""
    fig, ax = _ax(ax)
    t = np.asarray(time, float)
    v = np.asarray(values, float) * scale
    if logx:
        keep = t > 0
        t, v = t[keep], v[keep]
        ax.set_xscale("log")
    ax.plot(t, v, marker="o", ms=2.5, lw=1.4, label=label, **kw)
    ax.ticklabel_format(axis="y", useOffset=False) if ax.get_yscale() == "linear" else None
    if steps is not None:
        mark_steps(ax, steps)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if label:
        ax.legend(frameon=False, fontsize=8)
    return fig


def stress_time(time, stress, *, steps=None, component=(2, 2), scale=1e-3, unit="kPa", **kw):
    """Nominal stress versus time (``stress`` (n,) in Pa, or (n, 3, 3) histories), steps marked."""
    s = np.asarray(stress)
    if s.ndim == 3:
        s = s[:, component[0], component[1]]
    i, j = component
    return time_history(time, s, steps=steps, scale=scale, ylabel=f"nominal stress P{COMP[i]}{COMP[j]} [{unit}]",
                        **kw)


def stretch_time(time, stretch, *, steps=None, component=(2, 2), **kw):
    """Stretch versus time (``stretch`` (n,), or (n, 3, 3) histories of F), steps marked."""
    s = np.asarray(stretch)
    if s.ndim == 3:
        s = s[:, component[0], component[1]]
    i, j = component
    return time_history(time, s, steps=steps, ylabel=f"stretch F{COMP[i]}{COMP[j]} [-]", **kw)


def magnetization(time, m, *, reference=None, component=2, steps=None, label=None, ax=None):
    """Magnetization histories normalized by their value at ``reference`` time (default: the end of
    the first step if ``steps`` are given, else the last sample). ``m`` is (n, 3) or (n,)."""
    t = np.asarray(time, float)
    m = np.asarray(m, float)
    mc = m[:, component] if m.ndim == 2 else m
    if reference is None:
        reference = steps[0]["t_end"] if steps else t[-1]
    reference = float(reference)
    k = int(np.argmin(np.abs(t - reference)))
    ref = mc[k] if mc[k] != 0 else 1.0
    fig, ax = _ax(ax)
    ax.plot(t, mc / ref, lw=1.4, marker="o", ms=2, label=label)
    if steps is not None:
        mark_steps(ax, steps)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(f"m{COMP[component]} / m{COMP[component]}(t = {t[k]:.3g} s) [-]")
    ax.grid(alpha=0.3)
    if label:
        ax.legend(frameon=False, fontsize=8)
    return fig


def shear_loop(strain, stress, *, label=None, component=(1, 2), scale=1e-3, unit="kPa", ax=None, last_cycles=None,
               time=None, period=None):
    """Shear stress-strain loops (hysteresis): P23 against F23 by default.

    With ``time`` and ``period``, ``last_cycles`` keeps only the final cycles (the stabilized loop).
    """
    x = np.asarray(strain, float)
    y = np.asarray(stress, float)
    if x.ndim == 3:
        x = x[:, component[0], component[1]]
    if y.ndim == 3:
        y = y[:, component[0], component[1]]
    if last_cycles and time is not None and period:
        t = np.asarray(time)
        keep = t >= t[-1] - last_cycles * period - 1e-12
        x, y = x[keep], y[keep]
    fig, ax = _ax(ax)
    ax.plot(x, y * scale, lw=1.4, label=label)
    i, j = component
    ax.set_xlabel(f"shear F{COMP[i]}{COMP[j]} [-]")
    ax.set_ylabel(f"shear stress P{COMP[i]}{COMP[j]} [{unit}]")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.axvline(0, color="0.7", lw=0.6)
    ax.grid(alpha=0.3)
    if label:
        ax.legend(frameon=False, fontsize=8)
    return fig


def slice_map(field, *, axis=1, index=None, component=None, size=(1.0, 1.0, 1.0), phase=None, title=None,
              label="", cmap="viridis", ax=None):
    """A planar slice of a local field on the voxel grid (solver layout, (n1, n2, n3, ...)).

    axis : normal of the slice (0, 1, 2); index : voxel plane (default: middle);
    component : index into the trailing dimensions, e.g. 2 for b3 or (2, 2) for P33;
    phase : phase map to outline the particles.
    """
    f = np.asarray(field)
    if component is not None:
        comp = component if isinstance(component, tuple) else (component,)
        f = f[(Ellipsis,) + comp]
    if f.ndim != 3:
        raise ValueError(f"slice_map needs a scalar field on a 3-D grid (give component=), got shape {f.shape}")
    n = f.shape[axis]
    index = n // 2 if index is None else int(index)
    plane = np.take(f, index, axis=axis)
    rest = [a for a in range(3) if a != axis]
    extent = [0, size[rest[0]], 0, size[rest[1]]]
    fig, ax = _ax(ax, size=(5.0, 4.2))
    im = ax.imshow(plane.T, origin="lower", extent=extent, cmap=cmap, interpolation="nearest")
    if phase is not None:
        ph = np.take(np.asarray(phase), index, axis=axis)
        if ph.min() != ph.max():
            n0, n1 = ph.shape
            xs = (np.arange(n0) + 0.5) * size[rest[0]] / n0
            ys = (np.arange(n1) + 0.5) * size[rest[1]] / n1
            ax.contour(xs, ys, ph.T.astype(float), levels=[0.5], colors="w", linewidths=0.8)
    ax.set_xlabel(f"x{rest[0] + 1} [m]")
    ax.set_ylabel(f"x{rest[1] + 1} [m]")
    fig.colorbar(im, ax=ax, label=label)
    ax.set_title(title or f"slice x{axis + 1} = plane {index} of {n}", fontsize=10)
    return fig


def ensemble_band(x, samples, *, label="mean", band="std", ax=None, xlabel="", ylabel="", scale=1.0,
                  every=False):
    """Mean over realisations with a scatter band.

    samples : (n_realisations, n_points); band : "std" (mean +- one standard deviation) or "minmax";
    every : also draw every realisation, thin and faint, behind the band.
    """
    x = np.asarray(x, float)
    s = np.asarray(samples, float) * scale
    if s.ndim != 2 or s.shape[1] != x.size:
        raise ValueError(f"samples must be (n_realisations, {x.size}), got {s.shape}")
    mean = s.mean(axis=0)
    if band == "std":
        sd = s.std(axis=0, ddof=1) if s.shape[0] > 1 else np.zeros_like(mean)
        lo, hi, what = mean - sd, mean + sd, "+- 1 std"
    elif band == "minmax":
        lo, hi, what = s.min(axis=0), s.max(axis=0), "min-max"
    else:
        raise ValueError(f"band must be 'std' or 'minmax', got {band!r}")
    fig, ax = _ax(ax)
    if every:
        for i, row in enumerate(s):
            ax.plot(x, row, lw=0.6, color="0.55", alpha=0.45, zorder=1,
                    label="each realisation" if i == 0 else None)
    line, = ax.plot(x, mean, lw=1.6, zorder=3, label=f"{label} ({s.shape[0]} realisations)")
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.25, lw=0, label=what)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    return fig


# ------------------------------------------------------------------------------ result files


def main_component(F, P=None):
    """The loaded component of a history: the F component that changes most, else the P one."""
    F = np.asarray(F)
    dF = np.abs(F - F[:1]).max(axis=0)
    if dF.max() > 1e-12:
        return tuple(int(a) for a in np.unravel_index(np.argmax(dF), dF.shape))
    if P is not None:
        dP = np.abs(np.asarray(P)).max(axis=0)
        if dP.max() > 0:
            return tuple(int(a) for a in np.unravel_index(np.argmax(dP), dP.shape))
    return (2, 2)


def _label(attrs):
    name = attrs.get("scene_name") or "run"
    sched = attrs.get("schedule") or []
    if sched and not sched[0].get("quasi_static"):
        return f"{name}, step 1: {sched[0]['t_end'] - sched[0]['t_start']:.3g} s"
    return name


def plot_file(path, out_dir=None, *, component=None, field=None, field_component=None, axis=1, index=None,
              increment=None, fmt="png"):
    """The standard figures of one result file; returns the paths written.

    <stem>_history (stress-time and stretch-time with the steps marked), <stem>_stress_stretch,
    <stem>_magnetization (when the file has a magnetization history), <stem>_shear_loop (for shear
    loads) and <stem>_slice (a slice of a field of the last snapshot, or of ``increment``).
    """
    from .output import list_snapshots, read_attrs, read_history, read_snapshot

    path = Path(path)
    out_dir = Path(out_dir) if out_dir else path.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = path.stem
    attrs = read_attrs(path)
    h = read_history(path)
    steps = attrs.get("schedule") or None
    written = []
    if "time" not in h or len(h["time"]) < 1:
        raise ValueError(f"{path} holds no increments yet")
    t, F, P = h["time"], h["F"], h.get("P_mech", h["P"])
    comp = tuple(component) if component is not None else main_component(F, P)
    title = attrs.get("scene_name") or stem

    first = (steps[0]["t_end"] - steps[0]["t_start"]) if steps else 0.0
    logx = bool(steps) and first > 0 and t[-1] / first > 30
    fig, (a1, a2) = figure(1, 2)
    magnetic = bool((attrs.get("physics") or {}).get("magnetic"))
    sigma0 = float(((attrs.get("solver") or {}).get("info") or {}).get("stress_scale", 1e3))
    if magnetic and "b" in h and np.abs(P[:, comp[0], comp[1]]).max() < 1e-6 * sigma0:
        # the loaded component's stress is prescribed (zero): show the applied field instead
        time_history(t, np.asarray(h["b"])[:, 2], steps=steps, scale=1e3, ylabel="average field b3 [mT]",
                     ax=a1, logx=logx)
    else:
        stress_time(t, P, steps=steps, component=comp, ax=a1, logx=logx)
    stretch_time(t, F, steps=steps, component=comp, ax=a2, logx=logx)
    fig.suptitle(title, fontsize=10)
    written.append(save(fig, out_dir / f"{stem}_history.{fmt}"))

    fig = stress_stretch([(_label(attrs), F, P)], component=comp, title=title)
    written.append(save(fig, out_dir / f"{stem}_stress_stretch.{fmt}"))

    magnetic = bool((attrs.get("physics") or {}).get("magnetic"))
    for key in ("m", "M"):
        if magnetic and key in h and np.asarray(h[key]).ndim == 2 and np.any(np.asarray(h[key]) != 0):
            sines = [s for s in (steps or []) if s.get("waveform") == "sine"]
            if sines:  # during shear cycles, normalized by the value at the end of the field ramp
                t0 = sines[0]["t_start"]
                keep = t >= t0 - 1e-12
                fig = magnetization(t[keep], np.asarray(h[key])[keep], reference=t0, label=title,
                                    steps=[s for s in steps if s["t_end"] > t0 + 1e-12])
            else:
                fig = magnetization(t, h[key], steps=steps, label=title)
            written.append(save(fig, out_dir / f"{stem}_magnetization.{fmt}"))
            break

    if comp[0] != comp[1] and steps and any(s.get("waveform") == "sine" for s in steps):
        sine = [s for s in steps if s.get("waveform") == "sine"][-1]
        keep = t >= sine["t_start"] - 1e-12
        fig = shear_loop(F[keep], P[keep], component=comp, label=title)
        written.append(save(fig, out_dir / f"{stem}_shear_loop.{fmt}"))

    snaps = list_snapshots(path)
    if snaps:
        snap = read_snapshot(path, increment)
        name = field or ("b" if "b" in snap else "P")
        if name not in snap:
            raise ValueError(f"field {name!r} is not in the snapshot; it has "
                             f"{[k for k in snap if k not in ('increment', 'time')]}")
        arr = snap[name]
        fc = field_component
        if fc is None:
            fc = 2 if arr.ndim == 4 else (comp if arr.ndim == 5 else None)
        lab = name + ("".join(COMP[c] for c in (fc if isinstance(fc, tuple) else (fc,))) if fc is not None else "")
        unit = {"P": "Pa", "P_mech": "Pa", "pressure": "Pa", "b": "T", "B": "T", "H": "A/m", "h": "A/m",
                "m": "A/m", "u": "m"}.get(name, "-")
        fig = slice_map(arr, axis=axis, index=index, component=fc, size=attrs.get("rve_size", (1, 1, 1)),
                        phase=snap.get("phase"), label=f"{lab} [{unit}]",
                        title=f"{title}: {lab} at increment {snap['increment']} (t = {snap['time']:.3g} s)")
        written.append(save(fig, out_dir / f"{stem}_slice.{fmt}"))
    return written


def compare_files(paths, out, *, component=None):
    """Overlay the stress-stretch curves (and stress-time histories) of several result files."""
    from .output import read_attrs, read_history

    curves, hist = [], []
    for p in paths:
        attrs = read_attrs(p)
        h = read_history(p)
        lab = _label(attrs) if len(set(read_attrs(q).get("scene_name") for q in paths)) > 1 else \
            f"{Path(p).stem}: step 1 {attrs['schedule'][0]['t_end']:.3g} s"
        curves.append((lab, h["F"], h.get("P_mech", h["P"])))
        hist.append((lab, h["time"], h.get("P_mech", h["P"])))
    comp = tuple(component) if component is not None else main_component(curves[0][1], curves[0][2])
    fig, (a1, a2) = figure(1, 2)
    stress_stretch(curves, component=comp, ax=a1)
    for lab, t, P in hist:
        stress_time(t, P, component=comp, ax=a2, label=lab)
    return save(fig, out)
