"""softbody_server: real-time mass-spring soft bodies from any triangle mesh.

Data flows one way: mesh -> lattice -> model -> state -> frames -> viewers.
Viewers send commands back; they never touch the state.
"""

__version__ = "0.1.0"
