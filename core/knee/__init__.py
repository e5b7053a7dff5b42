"""The knee: anatomical frames, Grood-Suntay kinematics, knee model (ligaments, contact), ratio model."""
