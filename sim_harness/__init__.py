"""Simulated world: tissue scenes, the iiwa14 with the gamma probe, kinematics and IK, the RGBD camera and
target mask, the expert planner, demonstration collection and the closed-loop rollout harness.
"""
