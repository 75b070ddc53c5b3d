"""Triangle meshes and point clouds on disk and in memory, shared by every stage: the one mesh
type (:mod:`geometry.mesh`), OBJ and PLY read and write (:mod:`geometry.obj`,
:mod:`geometry.ply`), the ray-caster (:mod:`geometry.raycast`), quadric decimation
(:mod:`geometry.decimate`) and Draco (:mod:`geometry.draco`).

It imports no other package of the station: align, process and sim build on it.
"""


class GeometryError(ValueError):
    """A geometry file that cannot be read as what it claims (one line, names the file)."""
