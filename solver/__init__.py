"""The articulated metaball body model and its least-squares fitting (paper §2, §3).

numpy + numba; never imports bpy or cv2.
"""
