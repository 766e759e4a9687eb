"""The deployment control loop (``fvla-train deploy``): a trained policy on one fisheye and two
arms, observations built exactly as for training, inference off the control thread, safety by
construction, and the rollout recorded as a robot episode."""
