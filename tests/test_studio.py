"""`facepetsc studio`: one offline HTML file whose controls move the face from the basis.
In headless chromium (skipped without it): a control set through the page's test hook
gives the vertex positions the WebGL mesh draws, equal to the basis evaluated in Python
to 1e-4 mm, and the landmark table follows."""
import os

import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import shared_files
from test_basis import BASIS_TWO

from facepetsc import cli
from facepetsc.bench.headless import BROWSER, HeadlessPage
from facepetsc.outputs import landmarks as lm
from facepetsc.outputs.studio import control_matrix
from facepetsc.solvers.surface import basis as basislib

COMM = PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def studio(model_path, tmp_path_factory):
    model_path = COMM.bcast(model_path, root=0)
    # mktemp on every rank; rank 0's folder is the one used
    plan, basis, page = shared_files(tmp_path_factory.mktemp("studio"), ("b.toml", "b.h5", "studio.html"),
                                     {"b.toml": BASIS_TWO})
    assert cli.main(["basis", model_path, "--plan", plan, "--out", basis, "-q"]) == 0
    if COMM.rank == 0:
        assert cli.main(["studio", basis, "--out", page, "-q"]) == 0
    COMM.barrier()
    return {"basis": basis, "html": page, "folder": os.path.dirname(basis)}


def test_the_studio_is_one_offline_file(studio):
    text = open(studio["html"], encoding="utf-8").read()
    assert text.count("<script") == 3 and "src=" not in text.split("<body>")[1]   # plotly.js is inside
    assert "http://" not in text.split("STUDIO_DATA")[1] and "https://" not in text.split("STUDIO_DATA")[1]
    assert "mandible" in text and "maxilla" in text


@pytest.mark.skipif(BROWSER is None, reason="no headless browser installed (apt-get install chromium)")
def test_a_control_moves_the_displayed_face_as_the_basis_does(studio):
    if COMM.rank != 0:
        pytest.skip("one browser: rank 0's")
    b = basislib.read_basis(studio["basis"])
    frame = lm.movement_frame(b.attrs)          # the controls are in the clinical frame the basis carries
    assert "clinical_anterior" in b.attrs
    settings = {"mandible": {"advance": 3.2, "pitch": -4.5, "roll": 2.0}, "maxilla": {"shift": 1.1, "up": -0.7}}
    profile = os.path.join(studio["folder"], "browser")
    os.makedirs(profile, exist_ok=True)
    with HeadlessPage("file://" + os.path.abspath(studio["html"]), profile) as page:
        page.evaluate("studio.ready.then(() => 1)")
        before = page.evaluate("studio.displayed()")
        np.testing.assert_allclose(np.column_stack([before["x"], before["y"], before["z"]]), b.skin(None), atol=1e-4)
        for seg, values in settings.items():
            for control, value in values.items():
                page.evaluate(f"studio.set({seg!r}, {control!r}, {value}).then(() => 1)")
        shown = page.evaluate("studio.displayed()")
        table = page.evaluate("studio.landmarks()")
        ranges = np.array(page.evaluate("studio.ranges()"))
    moves = {seg: control_matrix(values, frame, b.centers[b.index(seg)]) for seg, values in settings.items()}
    want = b.skin(moves)
    got = np.column_stack([shown["x"], shown["y"], shown["z"]])
    assert np.abs(want - b.skin(None)).max() > 2.0     # the controls moved the face
    np.testing.assert_allclose(got, want, atol=1e-4)
    # the view's box holds the whole face (the axes are fixed around what the controls reach)
    assert np.all(got.min(axis=0) > ranges[:, 0]) and np.all(got.max(axis=0) < ranges[:, 1])
    # the landmark table: each landmark's movement as `facepetsc landmarks` measures it
    from facepetsc.outputs.studio import landmark_points
    points = landmark_points(b.skin0, b.tris, b.attrs)
    assert table, "no landmark in the table"
    for row in table:
        verts, w = points[row["name"]]
        d = w @ want[verts] - w @ b.skin0[verts]
        np.testing.assert_allclose(row["d"], d, atol=1e-6)
        assert abs(row["ant"] - d @ frame[0]) < 1e-6
