"""Synthetic parts with known answers, for tests, benches and studies (not the runtime).

``shapes``  analytic shapes (sphere, box, cube, torus, cylinder) and the sphere's
            exact spectrum (:data:`shapes.SPHERE_EIGENVALUES`)
``parts``   filleted boxes and the union of two cubes (the paper's Figure 1), with
            exact normals, areas, feature distances and reference meshes
``csg``     eight families of engineering parts as CSG solids, sampled by area
``scans``   scan simulation: plane cuts, limited views, noise, random poses
``meshes``  polycube meshes (the asymmetric bracket), samples of a mesh, a bump

It imports the core (``hks``) for its errors only; the core never imports it.
"""

from . import csg, meshes, parts, scans, shapes

__all__ = ["csg", "meshes", "parts", "scans", "shapes"]
