"""Results on disk: one HDF5 file per run, written increment by increment, plus an XDMF sidecar.

Layout of ``run.h5`` (all SI units)::

    /                      attrs: format = "fftmre-result", format_version, fftmre_version, status
                           ("running" | "completed" | "failed" | "interrupted" | "error"), error,
                           reason (the fftmre.Reason of a "failed" run, else ""),
                           scene (the scene's TOML text), scene_name, scene_digest, physics (JSON),
                           schedule (JSON: one entry per scene step), solver_options (JSON),
                           n_total (increments of the load), created, finished, command
    /history/<name>        one row per increment, row 0 = initial state: time, F, P, P_mech,
                           newton_iterations, krylov_iterations, cutbacks, wall_time, max_J_error,
                           residual, ... (every history the solver's Result has) and step (scene step
                           of the row, 0 for the initial state)
    /solver                attrs: info (JSON of Result.info), totals of the solver statistics
    /rve/phase             phase map (n1, n2, n3), attrs size, centres, radii
    /fields/phase          phase map in XDMF layout (see below), int32
    /fields/inc_000010/X   field snapshot X at increment 10 (attrs increment, time)
    /checkpoint/slot0|1    restart data of fftmre.solve; /checkpoint attrs latest, increment

Snapshots are stored in the layout ParaView reads: spatial axes reversed, (n3, n2, n1, c) with the
c = 1, 3 or 9 components in the solver's order (x1, x2, x3; tensors row by row), so that ParaView's
x axis is x1. :func:`read_snapshot` returns them in the solver's layout, (n1, n2, n3, 3, 3) etc.
The file is opened only for each write (histories after every increment), so a run that is killed
leaves a readable file holding everything up to its last increment; ``fftmre run --resume`` continues
from the last checkpoint.
"""
from __future__ import annotations

import datetime
import json
import os
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np

from ._version import __version__

__all__ = ["ResultWriter", "read_history", "read_attrs", "read_snapshot", "list_snapshots", "read_result",
           "read_checkpoint", "write_xdmf", "xdmf_path", "FORMAT", "FORMATS", "canonical_format", "OutputError"]

#: the family of fftmre's HDF5 files: one name per kind, in one place (attribute ``format`` at the root)
FORMATS = {"result": "fftmre-result", "ensemble": "fftmre-ensemble"}
#: names earlier versions wrote, read as today's
LEGACY_FORMATS = {"fftmre.ensemble": "fftmre-ensemble"}
FORMAT = FORMATS["result"]
FORMAT_VERSION = 1


def canonical_format(name):
    """The family's name of a file's ``format`` attribute (legacy names mapped; None stays None)."""
    if isinstance(name, bytes):
        name = name.decode()
    return LEGACY_FORMATS.get(name, name)


def _version():
    try:
        from importlib.metadata import version

        return version("fftmre")
    except Exception:  # pragma: no cover - not installed
        return __version__


def _json(obj):
    def default(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, (np.floating,)):
            return float(o)
        if isinstance(o, (set, tuple)):
            return list(o)
        return str(o)

    return json.dumps(obj, default=default)


def _now():
    return datetime.datetime.now().isoformat(timespec="seconds")


def xdmf_path(path):
    """The XDMF sidecar next to an HDF5 result: run.h5 -> run.xdmf."""
    return Path(path).with_suffix(".xdmf")


def _open(path, mode="r"):
    """Every open of a result file uses the same flags: HDF5 refuses to reopen a file in one process
    with different locking, and without locking `fftmre info` can read a file a run is writing."""
    return h5py.File(path, mode, locking=False)


def _open_read(path):
    return _open(path, "r")


def _to_xdmf_layout(arr):
    """(n1, n2, n3, *c) -> (n3, n2, n1, prod(c)) (or (n3, n2, n1) for scalars), C-contiguous."""
    a = np.asarray(arr)
    spatial = a.shape[:3]
    comps = int(np.prod(a.shape[3:])) if a.ndim > 3 else 0
    a = a.reshape(spatial + ((comps,) if comps else ()))
    axes = (2, 1, 0) + ((3,) if comps else ())
    return np.ascontiguousarray(a.transpose(axes))


def _from_xdmf_layout(arr, name):
    a = np.asarray(arr)
    if a.ndim == 4:
        a = a.transpose(2, 1, 0, 3)
        if a.shape[3] == 9:
            a = a.reshape(a.shape[:3] + (3, 3))
        return np.ascontiguousarray(a)
    return np.ascontiguousarray(a.transpose(2, 1, 0))


class ResultWriter:
    """Writes one run to ``path``; every method opens the file, writes, flushes and closes it."""

    def __init__(self, path):
        self.path = Path(path)
        self._schedule = None

    # ---- creation ---------------------------------------------------------------------------

    @classmethod
    def create(cls, path, scene, physics, rve, schedule, options, *, overwrite=False, command=None):
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; continue it with --resume or replace it with --force")
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        w = cls(path)
        try:
            text = scene.source if scene.source is not None else scene.to_toml()
        except Exception:
            text = repr(scene)
        with _open(path, "w") as f:
            a = f.attrs
            a["format"] = FORMAT
            a["format_version"] = FORMAT_VERSION
            a["fftmre_version"] = _version()
            a["status"] = "running"
            a["error"] = ""
            a["reason"] = ""
            a["scene"] = text
            a["scene_name"] = scene.name or ""
            a["scene_path"] = str(scene.path or "")
            a["scene_digest"] = scene.digest()
            a["physics"] = _json(physics.as_dict())
            a["schedule"] = _json(schedule)
            a["solver_options"] = _json(options)
            a["n_total"] = int(sum(r["increments"] for r in schedule))
            a["created"] = _now()
            a["command"] = " ".join(command if command is not None else sys.argv)
            g = f.create_group("rve")
            g.create_dataset("phase", data=np.asarray(rve.phase))
            g.attrs["size"] = np.asarray(rve.size, float)
            g.attrs["shape"] = np.asarray(rve.phase.shape, int)
            g.attrs["centres"] = np.asarray(getattr(rve, "centres", np.zeros((0, 3))), float).reshape(-1, 3)
            g.attrs["radii"] = np.asarray(getattr(rve, "radii", np.zeros(0)), float)
            g.attrs["info"] = _json(getattr(rve, "info", {}))
            f.create_group("history")
            fg = f.create_group("fields")
            fg.create_dataset("phase", data=_to_xdmf_layout(np.asarray(rve.phase, np.int32)))
            f.create_group("checkpoint")
            f.create_group("solver")
        w._schedule = schedule
        return w

    def attrs(self):
        return read_attrs(self.path)

    @property
    def schedule(self):
        if self._schedule is None:
            self._schedule = self.attrs().get("schedule", [])
        return self._schedule

    def _step_of(self, row):
        for r in self.schedule:
            if r["first_increment"] <= row <= r["last_increment"]:
                return r["step"]
        return 0

    # ---- histories ----------------------------------------------------------------------------

    def n_rows(self):
        with _open_read(self.path) as f:
            return f["history/time"].shape[0] if "history/time" in f else 0

    def append(self, result, offset=0):
        """Write the rows of ``result`` not yet in the file; result row r is file row offset + r."""
        names = list(getattr(result, "_HISTORY", ()))
        n_res = len(result.time)
        with _open(self.path, "a") as f:
            h = f["history"]
            n_file = h["time"].shape[0] if "time" in h else 0
            first = n_file - offset
            if first >= n_res:
                return 0
            if first < 0:
                raise ValueError(f"{self.path}: the file has {n_file} rows, the result starts at row {offset}")
            rows = range(first, n_res)
            for name in names:
                values = getattr(result, name, None)
                if values is None or len(values) < n_res:
                    continue
                block = [np.asarray(values[r]) for r in rows]
                if any(v.dtype == object for v in block):
                    continue
                block = np.stack(block)
                if name not in h:
                    if n_file:  # a history that appears later: pad earlier rows with NaN
                        pad = np.full((n_file,) + block.shape[1:], np.nan)
                        block_dtype = np.float64
                    else:
                        pad, block_dtype = None, (np.int64 if block.dtype.kind in "iub" else np.float64)
                    ds = h.create_dataset(name, shape=(0,) + block.shape[1:], maxshape=(None,) + block.shape[1:],
                                          dtype=block_dtype, chunks=(64,) + block.shape[1:])
                    if pad is not None:
                        ds.resize(n_file, axis=0)
                        ds[:] = pad
                ds = h[name]
                ds.resize(n_file + len(block), axis=0)
                ds[n_file:] = block
            steps = np.array([self._step_of(offset + r) for r in rows], np.int64)
            if "step" not in h:
                h.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(256,))
            h["step"].resize(n_file + len(steps), axis=0)
            h["step"][n_file:] = steps
            f.flush()
        return len(rows)

    def truncate(self, n_rows):
        """Keep the first ``n_rows`` history rows; drop snapshots after increment n_rows - 1."""
        with _open(self.path, "a") as f:
            for name, ds in f["history"].items():
                if ds.shape[0] > n_rows:
                    ds.resize(n_rows, axis=0)
            for name in list(f["fields"]):
                g = f["fields"][name]
                if isinstance(g, h5py.Group) and int(g.attrs.get("increment", -1)) > n_rows - 1:
                    del f["fields"][name]
        write_xdmf(self.path)

    # ---- fields ---------------------------------------------------------------------------------

    def has_snapshot(self, k):
        with _open_read(self.path) as f:
            return f"inc_{k:06d}" in f["fields"]

    def snapshot(self, k, t, fields, names="all"):
        """Store the local fields of increment ``k`` (solver layout) and refresh the XDMF sidecar."""
        keys = [n for n in fields if (names == "all" or n in names) and n != "phase"]
        with _open(self.path, "a") as f:
            fg = f["fields"]
            name = f"inc_{k:06d}"
            if name in fg:
                del fg[name]
            g = fg.create_group(name)
            g.attrs["increment"] = int(k)
            g.attrs["time"] = float(t)
            g.attrs["phase"] = names == "all" or "phase" in names
            for key in keys:
                arr = np.asarray(fields[key])
                if arr.ndim < 3 or arr.dtype == object:
                    continue
                g.create_dataset(key, data=_to_xdmf_layout(arr))
            f.flush()
        write_xdmf(self.path)

    # ---- checkpoints ---------------------------------------------------------------------------

    def checkpoint(self, state):
        """Store a restart dict of arrays in the slot not holding the latest one, then mark it latest."""
        with _open(self.path, "a") as f:
            cg = f["checkpoint"]
            latest = cg.attrs.get("latest", "")
            slot = "slot1" if latest == "slot0" else "slot0"
            g = cg.require_group(slot)
            g.attrs["complete"] = False
            f.flush()
            for key, value in state.items():
                arr = np.asarray(value)
                if arr.dtype == object:
                    continue
                if key in g and (g[key].shape != arr.shape or g[key].dtype != arr.dtype):
                    del g[key]
                if key in g:
                    g[key][...] = arr
                else:
                    g.create_dataset(key, data=arr)
            for key in list(g):
                if key not in state:
                    del g[key]
            g.attrs["complete"] = True
            g.attrs["increment"] = int(np.asarray(state.get("increment", -1)))
            f.flush()
            cg.attrs["latest"] = slot
            cg.attrs["increment"] = g.attrs["increment"]
            f.flush()

    def latest_checkpoint(self):
        return read_checkpoint(self.path)

    # ---- the end ------------------------------------------------------------------------------

    def set_status(self, status, error=""):
        with _open(self.path, "a") as f:
            f.attrs["status"] = status
            f.attrs["error"] = error

    def finish(self, status, result=None, error="", reason=""):
        with _open(self.path, "a") as f:
            f.attrs["status"] = status
            f.attrs["error"] = error or ""
            f.attrs["reason"] = str(reason or "")
            f.attrs["finished"] = _now()
            if result is not None:
                s = f["solver"]
                s.attrs["info"] = _json(getattr(result, "info", {}))
                h = f["history"]
                for name in ("newton_iterations", "krylov_iterations", "cutbacks", "wall_time"):
                    if name in h:
                        s.attrs[f"total_{name}"] = h[name][()].sum()
            f.flush()


# ----------------------------------------------------------------------------------- reading


def read_attrs(path):
    """Root attributes of a result file, JSON ones decoded."""
    with _open_read(path) as f:
        out = {}
        for k, v in f.attrs.items():
            if isinstance(v, bytes):
                v = v.decode()
            if k in ("physics", "schedule", "solver_options") and isinstance(v, str):
                try:
                    v = json.loads(v)
                except ValueError:
                    pass
            elif isinstance(v, np.generic):
                v = v.item()
            out[k] = v
        if out.get("format") != FORMAT:
            raise ValueError(f"{path} is not an fftmre result file (format {out.get('format')!r})")
        if "solver" in f:
            out["solver"] = {k: (json.loads(v) if k == "info" else (v.item() if isinstance(v, np.generic) else v))
                             for k, v in f["solver"].attrs.items()}
        if "rve" in f:
            out["rve_shape"] = tuple(int(x) for x in f["rve/phase"].shape)
            out["rve_size"] = tuple(float(x) for x in f["rve"].attrs["size"])
        if "checkpoint" in f and "latest" in f["checkpoint"].attrs:
            out["checkpoint_increment"] = int(f["checkpoint"].attrs["increment"])
        return out


def read_history(path):
    """All histories, {name: array with one row per increment}."""
    with _open_read(path) as f:
        return {k: ds[()] for k, ds in f["history"].items()}


def list_snapshots(path):
    """[(increment, time, [field names])] of the stored snapshots, in increment order."""
    out = []
    with _open_read(path) as f:
        for name, g in f["fields"].items():
            if isinstance(g, h5py.Group):
                names = list(g) + (["phase"] if g.attrs.get("phase", False) else [])
                out.append((int(g.attrs["increment"]), float(g.attrs["time"]), names))
    return sorted(out)


def read_snapshot(path, increment=None, names=None):
    """Fields of a snapshot (default: the last) in the solver's layout; adds "increment" and "time"."""
    snaps = list_snapshots(path)
    if not snaps:
        raise ValueError(f"{path} holds no field snapshots")
    if increment is None:
        increment = snaps[-1][0]
    with _open_read(path) as f:
        name = f"inc_{int(increment):06d}"
        if name not in f["fields"]:
            raise ValueError(f"{path} has no snapshot of increment {increment}; "
                             f"it has {[s[0] for s in snaps]}")
        g = f["fields"][name]
        out = {k: _from_xdmf_layout(ds[()], k) for k, ds in g.items() if names is None or k in names}
        if names is None or "phase" in names:
            out["phase"] = f["rve/phase"][()]
        out["increment"] = int(g.attrs["increment"])
        out["time"] = float(g.attrs["time"])
    return out


def read_checkpoint(path):
    """The latest complete checkpoint as a dict of arrays (0-d arrays as numpy scalars), or None."""
    with _open_read(path) as f:
        cg = f.get("checkpoint")
        if cg is None:
            return None
        order = [cg.attrs.get("latest", "")]
        order += [s for s in ("slot0", "slot1") if s not in order]
        best = None
        for slot in order:
            if slot in cg and cg[slot].attrs.get("complete", False):
                g = cg[slot]
                if best is None or slot == order[0]:
                    best = {k: ds[()] for k, ds in g.items()}
                    break
        return best


def read_result(path):
    """A :class:`fftmre.Result` with the histories of a file (and the last snapshot's fields)."""
    from .result import Result
    from .solver.errors import Reason

    hist = read_history(path)
    attrs = read_attrs(path)
    res = Result()
    for k, v in hist.items():
        setattr(res, k, v)
    res.converged = attrs.get("status") == "completed"
    res.error = attrs.get("error", "")
    res.info = dict(attrs.get("solver", {}).get("info", {}) or {})
    if res.info.get("stop_reason") in {r.value for r in Reason}:
        res.info["stop_reason"] = Reason(res.info["stop_reason"])
    try:
        snap = read_snapshot(path)
        res.fields = {k: v for k, v in snap.items() if k not in ("increment", "time")}
    except ValueError:
        pass
    return res


# ------------------------------------------------------------------------------------- XDMF


def write_xdmf(path):
    """(Re)write the XDMF sidecar of a result file: one uniform grid per snapshot, in time order."""
    path = Path(path)
    with _open_read(path) as f:
        n1, n2, n3 = (int(x) for x in f["rve/phase"].shape)
        L = [float(x) for x in f["rve"].attrs["size"]]
        h = [L[0] / n1, L[1] / n2, L[2] / n3]
        snaps = []
        for name, g in f["fields"].items():
            if isinstance(g, h5py.Group):
                items = [(k, ds.shape, ds.dtype) for k, ds in g.items()]
                snaps.append((int(g.attrs["increment"]), float(g.attrs["time"]), name, items,
                              bool(g.attrs.get("phase", False))))
        phase_shape = f["fields/phase"].shape if "phase" in f["fields"] else None
    snaps.sort()
    h5name = path.name
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    coll = ET.SubElement(domain, "Grid", Name="snapshots", GridType="Collection", CollectionType="Temporal")

    def item(parent, dims, dtype, ref):
        kind = "Int" if np.dtype(dtype).kind in "iu" else "Float"
        d = ET.SubElement(parent, "DataItem", Dimensions=" ".join(map(str, dims)), NumberType=kind,
                          Precision=str(np.dtype(dtype).itemsize), Format="HDF")
        d.text = f"{h5name}:{ref}"

    for k, t, name, items, with_phase in snaps:
        grid = ET.SubElement(coll, "Grid", Name=f"increment {k}", GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(t))
        ET.SubElement(grid, "Topology", TopologyType="3DCoRectMesh", Dimensions=f"{n3 + 1} {n2 + 1} {n1 + 1}")
        geo = ET.SubElement(grid, "Geometry", GeometryType="ORIGIN_DXDYDZ")
        o = ET.SubElement(geo, "DataItem", Dimensions="3", NumberType="Float", Precision="8", Format="XML")
        o.text = "0 0 0"
        s = ET.SubElement(geo, "DataItem", Dimensions="3", NumberType="Float", Precision="8", Format="XML")
        s.text = f"{h[2]!r} {h[1]!r} {h[0]!r}"
        for key, shape, dtype in items:
            comps = shape[3] if len(shape) == 4 else 1
            kind = {1: "Scalar", 3: "Vector", 9: "Tensor"}.get(comps)
            if kind is None:
                continue
            att = ET.SubElement(grid, "Attribute", Name=key, AttributeType=kind, Center="Cell")
            item(att, shape, dtype, f"/fields/{name}/{key}")
        if with_phase and phase_shape is not None:
            att = ET.SubElement(grid, "Attribute", Name="phase", AttributeType="Scalar", Center="Cell")
            item(att, phase_shape, np.int32, "/fields/phase")
    ET.indent(root)
    target = xdmf_path(path)
    tmp = target.with_suffix(".xdmf.tmp")
    text = '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n' + ET.tostring(root, encoding="unicode")
    tmp.write_text(text + "\n")
    os.replace(tmp, target)
    return target


class OutputError(ValueError):
    """An output file that cannot be created or written (a missing or read-only directory, a virtual
    file system such as /proc), found before any solving."""
