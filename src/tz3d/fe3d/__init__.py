"""The 3D solid-FE model: gmsh geometry and mesh cache, scikit-fem assembly, stresses, renders.

Importing this package imports neither gmsh nor pyvista; they load when a mesh is built or a
render is made.
"""

from tz3d.fe3d.assemble import SolidModel, assemble_track_3d
from tz3d.fe3d.geometry import Geometry, build_geometry
from tz3d.fe3d.mesh import TransitionMesh, transition_mesh

__all__ = ["SolidModel", "assemble_track_3d", "Geometry", "build_geometry", "TransitionMesh", "transition_mesh"]
