"""The picture helpers of ``service.render`` and ``service.colorbar`` (pure logic):
Lambert shading by normals, the colour bar and its labels, the deviation map."""

from __future__ import annotations

import numpy as np

from service.colorbar import ColorBar, draw_text, format_value
from service.render import coolwarm, deviation_colors, render, viridis
from synthetic import shapes


def _cube_faces() -> tuple[np.ndarray, np.ndarray]:
    p = shapes.cube(30000, seed=1)
    n = np.zeros_like(p)
    axis = np.argmax(np.abs(p), axis=1)  # the face a point lies on
    n[np.arange(len(p)), axis] = np.sign(p[np.arange(len(p)), axis])
    return p, n


def _face_means(img: np.ndarray) -> list[float]:
    """Mean brightness of the three visible faces of the cube seen from (35, 25)."""
    h, w = img.shape[:2]
    probes = [(int(0.25 * h), w // 2), (int(0.6 * h), int(0.36 * w)), (int(0.6 * h), int(0.64 * w))]
    return [float(img[y - 8 : y + 8, x - 8 : x + 8].mean()) for y, x in probes]


def test_normals_make_the_faces_of_a_uniform_cube_differ() -> None:
    p, n = _cube_faces()
    grey = np.full((len(p), 3), 200.0)
    shaded = _face_means(render(p, colors=grey, normals=n, width=400, height=400))
    flat = _face_means(render(p, colors=grey, normals=None, width=400, height=400))
    # each pair of faces of the shaded cube differs clearly (one light, Lambert)
    assert min(abs(a - b) for i, a in enumerate(shaded) for b in shaded[i + 1 :]) > 15, shaded
    # the sign of a normal does not matter: they are turned towards the camera
    flipped = _face_means(render(p, colors=grey, normals=-n, width=400, height=400))
    assert np.allclose(flipped, shaded)
    assert shaded != flat


def test_colour_bar_is_drawn_with_labels() -> None:
    p, n = _cube_faces()
    bar = ColorBar(colors=viridis, ticks=((0.0, "0.01"), (1.0, "0.2")), title=("HKS", "t = 1.5"))
    img = render(p, values=p[:, 2], normals=n, colorbar=bar, width=640, height=480)
    strip = img[:, -bar.width(2) :].astype(np.int16)
    yellow = (strip[..., 0] > 200) & (strip[..., 1] > 200) & (strip[..., 2] < 90)
    purple = (strip[..., 0] < 90) & (strip[..., 1] < 40) & (strip[..., 2] > 70)
    assert yellow.sum() > 100 and purple.sum() > 100
    assert np.argwhere(yellow)[:, 0].mean() < np.argwhere(purple)[:, 0].mean()  # top is high
    ink = (strip.max(axis=2) < 60).sum()  # the labels' text
    assert ink > 100
    # the cloud is fitted left of the bar: nothing of it under the bar
    assert (img[:, -bar.width(2) :] != 255).any(axis=2).mean() < 0.5


def test_text_and_numbers() -> None:
    img = np.full((20, 80, 3), 255, np.uint8)
    draw_text(img, 1, 1, "t = 0.5", scale=2)
    assert (img < 128).any()
    assert format_value(0.000123456) == "0.0001235"
    assert format_value(1.5e-7) == "1.5E-7" and format_value(2.0) == "2"


def test_deviation_colours_are_symmetric_and_clipped() -> None:
    d = np.array([-10.0, -3.0, -1.0, 0.0, 1.0, 3.0, 10.0])
    rgb = deviation_colors(d, 3.0)
    assert np.allclose(rgb[3], [221, 221, 221])  # zero: neutral grey
    assert np.allclose(rgb[0], rgb[1]) and np.allclose(rgb[-1], rgb[-2])  # clipped
    assert rgb[-1][0] > rgb[-1][2] and rgb[0][2] > rgb[0][0]  # red above, blue below
    # symmetric around 0: +-d sit at 0.5 +- d / (2 limit) of the map
    assert np.allclose(rgb[4], coolwarm(np.array([0.5 + 1 / 6]))[0])
    assert np.allclose(rgb[2], coolwarm(np.array([0.5 - 1 / 6]))[0])
