"""`facepetsc compare`: two predictions of the analytic face, on the same and on
different meshes, against the difference computed from the formula."""
import json

import numpy as np
import pytest
import synthetic_face as sf

from facepetsc import cli
from facepetsc.outputs import compare
from facepetsc.outputs.regions import REGIONS


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    folder = tmp_path_factory.mktemp("compare")
    spec = {"a": dict(soft_ratio=0.9), "b": dict(soft_ratio=0.6),
            "a_fine": dict(soft_ratio=0.9, dh=0.25, dl=1.0, model="volume", with_skull=False),
            "far": dict(shift=(0.0, 0.0, 900.0))}
    out = {}
    for key, kw in spec.items():
        path = str(folder / f"{key}.h5")
        out[key] = (path, sf.write_face_result(path, **kw))
    return out


def test_same_result_differs_by_nothing(results):
    path, _ = results["a"]
    r = compare.compare_results(path, path)
    assert r["free_skin"]["max_mm"] == 0.0
    assert all(r["regions"][k]["n"] > 0 and r["regions"][k]["max_mm"] == 0.0 for k in REGIONS)


def test_difference_equals_the_formula_per_region(results):
    (pa, info), (pb, _) = results["a"], results["b"]
    r = compare.compare_results(pa, pb)
    # the two differ by (0.9 - 0.6) x 8 mm x weight, along the face direction
    expected = np.linalg.norm(info["displacement"], axis=1) * (0.3 / 0.9)
    masks = r["fields"]["masks"]
    free = compare.read_skin(pa)["free"]
    for name in REGIONS:
        m = masks[name] & free
        got = r["regions"][name]
        assert got["n"] == int(m.sum()) > 0
        e = expected[m]
        assert abs(got["rms_mm"] - np.sqrt(np.mean(e ** 2))) < 1e-9
        assert abs(got["max_mm"] - e.max()) < 1e-9
        assert abs(got["p90_mm"] - np.percentile(e, 90)) < 1e-9
    chin = r["regions"]["chin"]
    assert abs(chin["max_mm"] - 2.4) < 0.01          # the chin's midline moves the full ramp
    # the chin region is where the landmarks say: between menton (-54) and B' (-36), |l| <= 25
    hl = info["hl"]
    inside = masks["chin"]
    assert np.all((hl[inside, 0] >= -54.2) & (hl[inside, 0] <= -35.9) & (np.abs(hl[inside, 1]) <= 25.0))


def test_different_meshes_same_field_agree(results):
    """A volume-style result (no skull, no dofs) on a 4x finer mesh with the same field."""
    (pa, _), (pf, _) = results["a"], results["a_fine"]
    r = compare.compare_results(pa, pf)
    assert r["b"]["model"] == "volume"
    assert r["free_skin"]["max_mm"] < 0.05, r["free_skin"]
    rb = compare.compare_results(pf, results["b"][0])           # and the other way round
    assert abs(rb["regions"]["chin"]["max_mm"] - 2.4) < 0.05


def test_compare_command_json_table_png(results, tmp_path, capsys):
    (pa, _), (pb, _) = results["a"], results["b"]
    png = tmp_path / "diff.png"
    assert cli.main(["compare", pa, pb, "--json", "--png", str(png)]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data["regions"]) == set(REGIONS) and data["free_skin"]["n"] > 0
    assert data["a"]["plan"] == "synthetic advance"
    import cv2
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 100
    assert cli.main(["compare", pa, pb]) == 0
    text = capsys.readouterr().out
    assert "chin" in text and "RMS mm" in text


def test_compare_bad_input(results, tmp_path, capsys):
    pa = results["a"][0]
    assert cli.main(["compare", pa, results["far"][0]]) == 2
    assert "not the same face" in capsys.readouterr().err
    assert cli.main(["compare", pa, str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    png = tmp_path / "never.png"
    assert cli.main(["compare", pa, pa, "--step-b", "9", "--png", str(png)]) == 2
    assert not png.exists()
