"""Reference motions and AMP features (spec 6): see docs/motions.md.

skeleton (FK, joint conventions), clip (Clip, the sampling rule), dataset (weighted YAML
sets, demo windows), amp (125-value frames, mask), conformance_amp, formats (poselib, AMASS,
BVH, npz), ops, quality, synth (built-in set), play (MuJoCo kinematic playback). The
quaternion / hinge helpers are in teamhoi.rotations. Importing this package imports no MuJoCo.
"""
