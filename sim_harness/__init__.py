"""Simulated world: tissue scenes, the iiwa14 with the gamma probe, IK, RGBD camera, target mask,
the expert planner, demonstration collection and the closed-loop rollout harness.
"""
