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
