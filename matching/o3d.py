"""Import open3d with libusb-1.0 preloaded (open3d's wheel links it; the PyPI package libusb-package ships it)."""

import ctypes

try:
    import libusb_package

    _lib = libusb_package.get_library_path()
    if _lib is not None:
        ctypes.CDLL(str(_lib), mode=ctypes.RTLD_GLOBAL)
except ImportError:  # a system libusb-1.0 (Debian libusb-1.0-0) serves as well
    pass

import open3d  # noqa: E402

o3d = open3d
