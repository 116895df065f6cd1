"""The native client: glfw + PyOpenGL (compatibility profile), never imported by the server.

Importing this package picks the GLX platform for PyOpenGL and the X11 build of the GLFW library
bundled with the ``glfw`` wheel unless the environment already chose (``PYOPENGL_PLATFORM``,
``PYGLFW_LIBRARY_VARIANT``): that pair works on X servers, Xvfb and XWayland alike.
"""

import os
import sys

if sys.platform.startswith("linux"):
    os.environ.setdefault("PYOPENGL_PLATFORM", "glx")
    os.environ.setdefault("PYGLFW_LIBRARY_VARIANT", "x11")
