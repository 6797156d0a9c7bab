"""Synthetic parts with known answers, for tests, benches and studies (not the runtime).

``shapes``  analytic shapes (sphere, box, cube, torus, cylinder) and the sphere's
            exact spectrum (:data:`shapes.SPHERE_EIGENVALUES`)
``parts``   filleted boxes and the union of two cubes (the paper's Figure 1), with
            exact normals, areas, feature distances and reference meshes
``csg``     eight families of engineering parts as CSG solids, sampled by area
``scans``   scan simulation: plane cuts, limited views, noise, random poses
``cad_meshes``  CAD-like parts as exact triangle meshes (CSG by manifold3d, a dev
            dependency imported on first use), binary STL, area-uniform sampling,
            refinement and the mesh FEM reference of ``bench/accuracy.py``
``meshes``  polycube meshes (the asymmetric bracket), samples of a mesh, a bump
``scanner`` what a scanner sees: single views (hidden point removal, incidence),
            a table under the part, islands, flying pixels, speckle

It imports the core (``hks``) for its errors only; the core never imports it.
"""

from . import cad_meshes, csg, meshes, parts, scanner, scans, shapes

__all__ = ["cad_meshes", "csg", "meshes", "parts", "scanner", "scans", "shapes"]
