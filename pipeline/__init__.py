"""orthopose: pose of a cooperative cubesat from the emitters on its corners.

Data flows one way: frames -> detect -> label -> solve -> writers.
Pose convention everywhere: ``X_cam = R @ X_body + t`` (T_cam_target).
"""
__version__ = "0.1.0"
