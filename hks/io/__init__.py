"""Point-cloud readers (PLY, PCD, XYZ/PTS/TXT/CSV, NPY, LAS/LAZ, E57), mesh readers
(STL, OBJ, OFF, PLY with faces: :mod:`.mesh`) and a PLY writer.

The readers are our own, in numpy: they check every count a header declares
against the file's size *before* allocating anything (an upload that claims 10^9
vertices in 100 bytes must fail at once, not after a 24 GB allocation), and
their errors are :class:`~hks.errors.InvalidCloudError` sentences that name the
problem (and, for text, the line).  ``binary_compressed`` PCD is decoded here
too (:mod:`hks.lzf`, its sizes checked against the header first): Open3D's
decoder read past its buffers on a lying header.

Scanner formats use their reference libraries, imported only when such a file
is read (the optional ``scanners`` extra): LAS and LAZ with laspy (LAZ through
its lazrs backend; scaled and offset coordinates, the declared point count
checked before reading), E57 with pye57 (every scan of the file, each with its
pose applied, in file order; points flagged invalid are skipped, so a row of
an E57 file is its row among the valid points).

``load_points`` returns raw float64 xyz (no cleaning, NaN kept);
``read_point_cloud`` adds :func:`hks.cleaning.clean_points`.

Modules: :mod:`.sniff` (which format), :mod:`.source` (the file being read and the
checks every reader shares), one module per format family (:mod:`.ply`,
:mod:`.pcd`, :mod:`.npy`, :mod:`.text`, :mod:`.scanners`, :mod:`.mesh`) and :mod:`.load`
(dispatch and cleaning).
"""

from __future__ import annotations

from .load import load_file, load_points, read_mesh, read_point_cloud
from .ply import write_ply
from .sniff import SUPPORTED_FORMATS, TEXT_FORMATS, sniff_format
from .source import LoadedPoints
from .text import TEXT_SLACK_LINES, TextRowCounter

__all__ = [
    "SUPPORTED_FORMATS",
    "TEXT_FORMATS",
    "TEXT_SLACK_LINES",
    "LoadedPoints",
    "TextRowCounter",
    "load_file",
    "load_points",
    "read_mesh",
    "read_point_cloud",
    "sniff_format",
    "write_ply",
]
