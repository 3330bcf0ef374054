"""result.h5: written step by step by `facepetsc simulate`, read by render/export/inspect.

Layout in docs/schema.md. While a run is going the file is `<out>.partial`;
each finished step is flushed before the next starts, so `--resume` can go on
from the last one; the file is renamed to its final name only when the last
step is written. An XDMF file beside it lets ParaView open the steps.
"""
import json
import os

import numpy as np

from .errors import InputError
from .schema import RESULT_FORMAT, check_format, open_h5, write_dataset, write_root_attrs

RESULT_DATASETS = {
    "mesh/uv": ("mm", "parameter coordinates of the skin vertices"),
    "mesh/triangles": ("1", "vertex indices, counter-clockwise in (u, v)"),
    "initial/skin": ("mm", "skin vertex positions before surgery"),
    "initial/skull": ("mm", "skull attachment points before surgery"),
    "initial/dofs": ("mm", "initial DOF vector a_init, columns x, y, z"),
    "free/vertex": ("1", "1 where the vertex has free DOFs (non-rigid)"),
}
STEP_DATASETS = {
    "skin": ("mm", "skin vertex positions after this step"),
    "displacement": ("mm", "skin minus initial skin"),
    "skull": ("mm", "moved skull attachment points"),
    "dofs": ("mm", "DOF vector after this step, columns x, y, z"),
}


def partial_path(path):
    return os.fspath(path) + ".partial"


def step_name(k):
    return f"steps/{k:04d}"


class ResultWriter:
    """Rank-0 writer of a result file; use create() or resume()."""

    def __init__(self, path, h5):
        self.path = os.fspath(path)
        self.h5 = h5

    @classmethod
    def create(cls, path, initial, root_attrs, parameters):
        """New `<path>.partial` with the mesh and the initial state.

        initial: dict with the RESULT_DATASETS names."""
        import h5py
        tmp = partial_path(path)
        os.makedirs(os.path.dirname(os.path.abspath(tmp)), exist_ok=True)
        h5 = h5py.File(tmp, "w")
        write_root_attrs(h5, RESULT_FORMAT, parameters, steps_done=0, **root_attrs)
        for name, data in initial.items():
            write_dataset(h5, name, data, table=RESULT_DATASETS)
        h5.create_group("steps")
        h5.flush()
        return cls(path, h5)

    @classmethod
    def resume(cls, path):
        """Re-open `<path>.partial`; returns (writer, steps_done)."""
        import h5py
        tmp = partial_path(path)
        if not os.path.exists(tmp):
            raise InputError(f"--resume: no unfinished run at {tmp}")
        h5 = h5py.File(tmp, "a")
        check_format(h5, RESULT_FORMAT, tmp)
        done = int(h5.attrs["steps_done"])
        # a step group beyond steps_done was cut short: drop it
        for key in list(h5["steps"].keys()):
            if int(key) > done:
                del h5["steps"][key]
        return cls(path, h5), done

    def last_step(self):
        """(dofs, skull) of the last finished step, or of the initial state."""
        done = int(self.h5.attrs["steps_done"])
        if done == 0:
            return self.h5["initial/dofs"][()], self.h5["initial/skull"][()]
        g = self.h5[step_name(done)]
        return g["dofs"][()], g["skull"][()]

    def write_step(self, k, data, attrs):
        """Write step k (1-based) and mark it finished (flushed to disk)."""
        g = self.h5.create_group(step_name(k))
        for name, values in data.items():
            units, desc = STEP_DATASETS[name]
            write_dataset(g, name, values, units=units, description=desc)
        for key, value in attrs.items():
            g.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value
        self.h5.attrs["steps_done"] = k
        self.h5.flush()
        write_xdmf(self.path, self.h5)

    def set_attrs(self, **attrs):
        for key, value in attrs.items():
            self.h5.attrs[key] = json.dumps(value) if isinstance(value, (dict, list, tuple)) else value

    def finish(self):
        """Close and rename to the final name (the XDMF already points there)."""
        self.h5.close()
        os.replace(partial_path(self.path), self.path)

    def close(self):
        self.h5.close()


def write_xdmf(path, h5):
    """XDMF 3 temporal collection of the steps (step 0 = initial) beside `path`."""
    nt = h5["mesh/triangles"].shape[0]
    nv = h5["initial/skin"].shape[0]
    fname = os.path.basename(os.fspath(path))
    done = int(h5.attrs["steps_done"])
    grids = []
    for k in range(done + 1):
        geom = "initial/skin" if k == 0 else f"{step_name(k)}/skin"
        disp = None if k == 0 else f"{step_name(k)}/displacement"
        attr = "" if disp is None else (
            f'<Attribute Name="displacement_mm" AttributeType="Vector" Center="Node">'
            f'<DataItem Dimensions="{nv} 3" NumberType="Float" Precision="8" Format="HDF">{fname}:/{disp}</DataItem>'
            f'</Attribute>')
        grids.append(
            f'<Grid Name="step{k}" GridType="Uniform"><Time Value="{k}"/>'
            f'<Topology TopologyType="Triangle" NumberOfElements="{nt}">'
            f'<DataItem Dimensions="{nt} 3" NumberType="Int" Precision="8" Format="HDF">{fname}:/mesh/triangles</DataItem>'
            f'</Topology><Geometry GeometryType="XYZ">'
            f'<DataItem Dimensions="{nv} 3" NumberType="Float" Precision="8" Format="HDF">{fname}:/{geom}</DataItem>'
            f'</Geometry>{attr}</Grid>')
    text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
            '<Grid Name="skin" GridType="Collection" CollectionType="Temporal">'
            + "".join(grids) + "</Grid></Domain></Xdmf>\n")
    xdmf = os.path.splitext(os.fspath(path))[0] + ".xdmf"
    with open(xdmf + ".tmp", "w") as f:
        f.write(text)
    os.replace(xdmf + ".tmp", xdmf)


def read_result(path):
    """Everything in a finished result file as a dict; steps as a list of dicts."""
    with open_h5(path) as h5:
        check_format(h5, RESULT_FORMAT, path)
        out = {name: h5[name][()] for name in RESULT_DATASETS if name in h5}
        out["attrs"] = dict(h5.attrs)
        steps = []
        for key in sorted(h5["steps"].keys()):
            g = h5["steps"][key]
            step = {name: g[name][()] for name in STEP_DATASETS if name in g}
            step["attrs"] = dict(g.attrs)
            steps.append(step)
        out["steps"] = steps
    return out
