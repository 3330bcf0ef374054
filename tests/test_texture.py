"""The (u, v) texture-map convention shared by painters and `simulate`."""
import numpy as np
import pytest

from facepetsc import texture
from facepetsc.errors import InputError


def test_uv_to_pixel_convention():
    lo, hi = (0.0, 10.0), (100.0, 60.0)          # u in 0..100, v in 10..60
    shape = (5, 10)                               # H rows, W cols: 10 x 10 mm pixels
    uv = np.array([[0.0, 10.0],                   # min u, min v: row 0 (top), col 0
                   [100.0, 60.0],                 # max u, max v: last row, last col
                   [100.0, 10.0],                 # max u, min v: top right
                   [0.0, 60.0],                   # min u, max v: bottom left
                   [15.0, 25.0],                  # inside pixel (1, 1)
                   [20.0, 30.0],                  # on a pixel edge: the pixel with the larger index
                   [-5.0, 70.0]])                 # outside the box: clipped to the border
    row, col = texture.uv_to_pixel(uv, lo, hi, shape)
    assert row.tolist() == [0, 4, 0, 4, 1, 2, 4]
    assert col.tolist() == [0, 9, 9, 0, 1, 2, 0]
    # a colour channel axis in shape changes nothing
    row3, col3 = texture.uv_to_pixel(uv, lo, hi, shape + (3,))
    assert row3.tolist() == row.tolist() and col3.tolist() == col.tolist()
    # pixel centres map back into their own pixel
    rr, cc = np.meshgrid(np.arange(5), np.arange(10), indexing="ij")
    centres = texture.pixel_to_uv(rr, cc, lo, hi, shape)
    assert centres[0, 0].tolist() == [5.0, 15.0]
    r2, c2 = texture.uv_to_pixel(centres.reshape(-1, 2), lo, hi, shape)
    assert np.array_equal(r2, rr.ravel()) and np.array_equal(c2, cc.ravel())
    with pytest.raises(InputError):
        texture.uv_to_pixel(uv, (0.0, 0.0), (0.0, 1.0), shape)


def test_bc_map_round_trip_through_png(tmp_path):
    # a regular (u, v) grid mesh; free = a disc in the lower middle (the chin)
    u, v = np.meshgrid(np.linspace(0, 200, 41), np.linspace(0, 120, 25))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    ij = np.arange(uv.shape[0]).reshape(25, 41)
    a, b, c, d = ij[:-1, :-1], ij[:-1, 1:], ij[1:, :-1], ij[1:, 1:]
    tri = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    free = np.hypot(uv[:, 0] - 100, uv[:, 1] - 90) < 30
    img = texture.bc_template(uv, tri, free, (240, 400))
    assert img.shape == (240, 400, 3) and img.dtype == np.uint8
    # the free disc is low in the image (large v = large row), as the convention says
    rows = np.nonzero((img[..., 0] > img[..., 2]).any(axis=1))[0]
    assert rows.min() > 100 and rows.max() == 239
    png = tmp_path / "bc.png"
    texture.write_rgb(png, img)
    back = texture.read_rgb(png)                  # RGB, not OpenCV's BGR
    assert np.array_equal(back, img)
    assert np.array_equal(texture.free_from_rgb(back, uv), free)
    # painted by hand: pure red / pure blue halves
    hand = np.zeros((10, 20, 3), np.uint8)
    hand[:, :10] = (255, 0, 0)
    hand[:, 10:] = (0, 0, 255)
    assert np.array_equal(texture.free_from_rgb(hand, uv), uv[:, 0] < 100)
    # shaded by the relief of a surface: still red where free, blue where rigid
    th = uv[:, 0] / 200 * 2 * np.pi
    r = 80 + 10 * np.exp(-((uv[:, 0] - 100) ** 2 + (uv[:, 1] - 50) ** 2) / 200.0)    # a "nose"
    skin = np.stack([r * np.cos(th), r * np.sin(th), uv[:, 1]], axis=1)
    shaded = texture.bc_template(uv, tri, free, (240, 400), skin=skin)
    assert len(np.unique(shaded[..., 2])) > 5
    assert np.array_equal(texture.free_from_rgb(shaded, uv), free)
    with pytest.raises(InputError, match="RGB"):
        texture.free_from_rgb(hand[..., 0], uv)
    with pytest.raises(InputError, match="no such image"):
        texture.read_rgb(tmp_path / "missing.png")
