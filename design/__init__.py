"""FCSO: Fingerpad Customisation with Set Operators (thesis chapter 5).

Pipeline modules (each usable alone, arrays/meshes in, arrays/meshes out, SI units inside):
`config` (YAML -> validated config), `parts` (bunny scaling, generated test parts, flat finger),
`stable_poses`, `sampler` (sliding sample pairs + feasibility), `setops` (manifold3d booleans,
volume-ratio filter, fingerpads), `quality` (RLES, contact area, E, Q), `fuse` (print-ready
finger STL), `render`, `pipeline` (the whole chain), `cli` (`cell fcso`), and `grasp_test`
(pybullet precision and stability tests).
"""
