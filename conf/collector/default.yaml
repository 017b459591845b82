frames_per_batch: 1024   # env frames = env steps x copies
total_frames: 2000000
max_agent_steps: null
init_random_frames: 0
