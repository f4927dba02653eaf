"""vlarmor: red-team and harden Vision-Language-Action policies against printable patches."""

from vlarmor.errors import VlarmorError

__version__ = "0.1.0"
__all__ = ["VlarmorError", "__version__"]
