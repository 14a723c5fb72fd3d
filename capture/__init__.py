"""From calibrated camera images to observations (paper §3.1, §3.3, §3.4).

OpenCV + numpy; never imports bpy.
"""
