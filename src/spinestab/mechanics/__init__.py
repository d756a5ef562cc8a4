"""The mechanics of the trunk: the immutable model, muscle geometry and curves, rigid-body
dynamics about L5-S1, motions, per-frame problems, stability and moment capacity.

Nothing here reads files, solves optimisation problems or integrates in time."""
