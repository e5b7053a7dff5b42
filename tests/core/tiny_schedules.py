"""Run configurations for tests that need whole runs, not accuracy: two local 'lm' stages at 1/2 resolution.

``TINY``: single-body tracking in one process, no confidence pass; ``TINY_MBMBT``: the same
with MbMBT's steps cut to a few evaluations (no depth profile).
"""

TINY = """
[tracking]
processes = 1
confidence = false
single_view_levels = []
multi_view_levels = []
keyframe_final_levels = []

[[tracking.keyframe_levels]]
scale = 0.5
optimizer = "lm"
max_evals = 3
box_frac = 0.5
drr_method = "splat"

[[tracking.levels]]
scale = 0.5
optimizer = "lm"
max_evals = 3
box_frac = 0.2
drr_method = "splat"
"""

TINY_MBMBT = TINY + """
[mbmbt]
processes = 1
step2_max_evals = 2
step3_max_evals = 2
depth_scan_mm = 0.0

[[mbmbt.step1_levels]]
scale = 0.5
optimizer = "lm"
max_evals = 3
box_frac = 0.2
drr_method = "splat"
"""
