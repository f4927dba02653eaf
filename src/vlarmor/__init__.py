"""vlarmor: red-team and harden Vision-Language-Action policies against printable patches."""

from vlarmor.allocator import keep_freed_memory
from vlarmor.errors import VlarmorError

keep_freed_memory()  # before the first tensor: see vlarmor.allocator

__version__ = "0.1.0"
__all__ = ["VlarmorError", "__version__"]
