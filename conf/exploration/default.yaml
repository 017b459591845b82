eps_start: 1.0
eps_end: 0.05
decay_frac: null
decay_frames: 100000
spread: 0.0
