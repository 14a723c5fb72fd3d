"""The articulated metaball body model and its least-squares fitting (paper §2, §3).

numpy + numba; never imports bpy or cv2.
"""

from . import kernel_cache

kernel_cache.configure()  # before any kernel is defined (kernel_cache.py says why)
