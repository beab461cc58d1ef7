"""Simulated world: tissue scenes, the robot and probe, IK, camera, planner, collection, rollout.

The iiwa14 carries the gamma probe; the room also holds the RGBD camera, the target mask, the
expert planner, demonstration collection and the closed-loop rollout harness.
"""
