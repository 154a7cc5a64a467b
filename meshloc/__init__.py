"""meshloc: visual localization against 3D meshes by render-and-match."""

from meshloc.geometry.camera import Camera, CameraError
from meshloc.geometry.pose import Pose, PoseError
from meshloc.geometry.scene import MeshPart, MeshScene

__version__ = "0.1.0"

__all__ = ["Camera", "CameraError", "MeshPart", "MeshScene", "Pose", "PoseError", "__version__"]
