"""meshloc: visual localization against 3D meshes by render-and-match."""

from meshloc.camera import Camera, CameraError
from meshloc.pose import Pose, PoseError
from meshloc.scene import MeshPart, MeshScene

__version__ = "0.1.0"

__all__ = ["Camera", "CameraError", "MeshPart", "MeshScene", "Pose", "PoseError", "__version__"]
