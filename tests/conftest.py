from sb3_metashape.common.threads import set_torch_threads

# One torch thread per test worker (override with SB3_METASHAPE_TORCH_THREADS): on a 2-core box, extra threads
# next to a busy process slow DQN down ~10x.
set_torch_threads()
