"""`facepetsc inspect` on model, result and foreign files."""
import h5py
import numpy as np

from facepetsc import cli
from facepetsc.outputs.inspect import summarise
from facepetsc.schema import RESULT_FORMAT, write_dataset, write_root_attrs


def test_inspect_result_with_steps(tmp_path, capsys):
    p = tmp_path / "result.h5"
    with h5py.File(p, "w") as h5:
        write_root_attrs(h5, RESULT_FORMAT, {"steps": 2, "element": "hct"}, model="m.h5", ranks=2)
        write_dataset(h5, "initial/skin", np.zeros((4, 3)), units="mm", description="skin before surgery")
        for k in (1, 2):
            g = h5.create_group(f"steps/{k:04d}")
            g.attrs["fraction"] = k / 2
            write_dataset(h5, f"steps/{k:04d}/displacement", np.full((4, 3), k * 1.0), units="mm",
                          description="skin - initial skin")
    assert cli.main(["inspect", str(p)]) == 0
    out = capsys.readouterr().out
    assert "facepetsc-result" in out and "steps: 2" in out and "0002" in out and "fraction" in out
    assert "/initial/skin: (4, 3) float64, units mm" in out
    assert "element = hct" in out


def test_inspect_any_hdf5_and_errors(tmp_path, capsys):
    p = tmp_path / "plain.h5"
    with h5py.File(p, "w") as h5:
        h5["x"] = np.array([1.0, np.nan, 3.0])
        h5["names"] = np.array([b"a", b"b"])
    lines = summarise(str(p))
    assert any("NaN" in line for line in lines)
    bad = tmp_path / "not.h5"
    bad.write_text("hello")
    assert cli.main(["inspect", str(bad)]) != 0
    assert "not a readable HDF5" in capsys.readouterr().err
    assert cli.main(["inspect", str(tmp_path / "missing.h5")]) != 0



def _big_result(tmp_path, ndatasets=2000):
    """A file whose summary is far longer than a pipe's buffer (64 KiB)."""
    p = tmp_path / "result.h5"
    with h5py.File(p, "w") as h5:
        write_root_attrs(h5, RESULT_FORMAT, {"steps": 1}, model="m.h5", ranks=1)
        for k in range(ndatasets):
            write_dataset(h5, f"extra/d{k:05d}", np.zeros(3), units="mm", description="x" * 40)
    return p


def test_inspect_into_a_closed_pipe_stops_quietly(tmp_path):
    """`facepetsc inspect f.h5 | head -c 10`: no PETSc signal abort, no error line, SIGPIPE's exit code."""
    import subprocess
    p = _big_result(tmp_path)
    proc = subprocess.run(["bash", "-c", f"facepetsc inspect {p} | head -c 10 >/dev/null; "
                                         "echo rc=${PIPESTATUS[0]} >&2"], capture_output=True, text=True, timeout=120)
    assert proc.stderr.strip() == "rc=141", proc.stderr


def test_petsc_options_refused_by_commands_without_petsc(tmp_path):
    import pytest
    p = _big_result(tmp_path, ndatasets=1)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["inspect", str(p), "-ksp_type", "cg"])
    assert exit_info.value.code == 2


def test_inspect_lists_external_links_and_their_targets(tmp_path):
    model = tmp_path / "model.h5"
    with h5py.File(model, "w") as h5:
        write_dataset(h5, "bone/vertices", np.zeros((5, 3)), units="mm", description="bone")
    p = tmp_path / "plain.h5"
    with h5py.File(p, "w") as h5:
        h5["bone/vertices"] = h5py.ExternalLink(str(model), "/bone/vertices")
        h5["bone/triangles"] = h5py.ExternalLink(str(model), "/bone/missing")
    lines = summarise(str(p))
    assert f"  /bone/vertices -> {model}:/bone/vertices (external link): (5, 3) float64, units mm" in lines
    assert f"  /bone/triangles -> {model}:/bone/missing (external link): target not found" in lines
