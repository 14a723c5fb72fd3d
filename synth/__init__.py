"""Synthetic calibrated sequences with ground truth (issue 8): motions of the body model,
a bpy + Cycles renderer of its exact isosurface, and the sequence writer (`./mocap synth`)."""
