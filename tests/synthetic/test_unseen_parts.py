"""synthetic.cad_meshes: the part families kept out of the operator's tuning.

bench/accuracy.py judges the operator on them ("new ..." rows,
docs/accuracy.md "Parts not tuned on") against their own meshes' FEM, so
each must be the part it says: closed, consistently oriented outwards, of
the area its dimensions give, with the holes (genus) and walls it has.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable

import numpy as np
import pytest

pytest.importorskip("manifold3d")

from synthetic import cad_meshes as cm

FAMILIES: dict[str, tuple[Callable[[], cm.Mesh], int]] = {
    # name: (build, genus: through-holes)
    "pipe": (cm.pipe, 1),
    "slotted plate": (cm.slotted_plate, 2),
    "channel": (cm.channel, 4),
    "stepped shaft": (cm.stepped_shaft, 0),
    "flange": (cm.flange, 7),
    "gear": (cm.gear, 1),
}


def _polygon_perimeter(r: float, n: int) -> float:
    return 2 * n * r * math.sin(math.pi / n)


def _polygon_area(r: float, n: int) -> float:
    return 0.5 * n * r * r * math.sin(2 * math.pi / n)


@pytest.mark.parametrize("name", list(FAMILIES))
def test_closed_outward_with_its_holes(name: str) -> None:
    build, genus = FAMILIES[name]
    mesh = build()
    f = mesh.faces
    # closed and consistently oriented: every directed edge once, its reverse once
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert np.unique(directed, axis=0).shape[0] == directed.shape[0]
    undirected, count = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)
    assert (count == 2).all()
    # outwards: positive enclosed volume
    v = mesh.vertices[f]
    volume = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6
    assert volume > 0
    # Euler characteristic of a closed orientable surface: 2 - 2 * genus
    n_vertices = np.unique(f).size
    assert n_vertices - undirected.shape[0] + f.shape[0] == 2 - 2 * genus


def test_pipe_area_and_wall() -> None:
    wall, outer, length, seg = 0.03, 0.15, 1.0, 96
    mesh = cm.pipe(wall, outer, length)
    inner = outer - wall
    exact = length * (_polygon_perimeter(outer, seg) + _polygon_perimeter(inner, seg))
    exact += 2 * (_polygon_area(outer, seg) - _polygon_area(inner, seg))
    assert mesh.area == pytest.approx(exact, rel=1e-9)
    assert cm.wall_thickness(mesh) == pytest.approx(wall, rel=0.05)


def test_slotted_plate_area() -> None:
    t = 0.03
    mesh = cm.slotted_plate(t)
    # faces: plate minus slot (0.4 x 0.12 + a disk of 0.06), hole 0.07, notch 0.16 x 0.1
    face = 0.6 - (0.4 * 0.12 + math.pi * 0.06**2) - math.pi * 0.07**2 - 0.16 * 0.1
    rim = 2 * 1.6 + 2 * 0.1  # the outline, the notch's two sides added
    rim += 2 * 0.4 + 2 * math.pi * 0.06 + 2 * math.pi * 0.07  # slot and hole walls
    assert mesh.area == pytest.approx(2 * face + t * rim, rel=1e-3)  # facets: inscribed


def test_channel_sheet_thickness() -> None:
    for sheet in (0.02, 0.03):
        assert cm.wall_thickness(cm.channel(sheet)) == pytest.approx(sheet, rel=0.05)


def test_stepped_shaft_area_is_the_revolved_profiles() -> None:
    mesh = cm.stepped_shaft()
    # profile (radius, axial) as in the generator: a surface of revolution of a
    # polyline has area sum pi (r1 + r2) |segment|
    profile = [
        (0.0, 0.0),
        (0.10, 0.0),
        (0.12, 0.02),
        (0.12, 0.30),
        (0.09, 0.30),
        (0.09, 0.50),
        (0.072, 0.50),
        (0.072, 0.53),
        (0.09, 0.53),
        (0.09, 0.70),
        (0.06, 0.70),
        (0.06, 0.985),
        (0.045, 1.0),
        (0.0, 1.0),
    ]
    exact = sum(
        math.pi * (r1 + r2) * math.hypot(r2 - r1, z2 - z1)
        for (r1, z1), (r2, z2) in itertools.pairwise(profile)
    )
    assert mesh.area == pytest.approx(exact, rel=2e-3)  # 96 facets around
    assert np.ptp(mesh.vertices[:, 2]) == pytest.approx(1.0)  # revolved about z


def test_gear_has_its_teeth() -> None:
    teeth = 24
    mesh = cm.gear(teeth)
    v = mesh.vertices
    r = np.hypot(v[:, 0], v[:, 1])
    tips = v[np.isclose(r, 0.47)]
    angle = np.unique(np.round(np.degrees(np.arctan2(tips[:, 1], tips[:, 0])), 6))
    assert angle.size == 2 * teeth  # two corners of each tip land
