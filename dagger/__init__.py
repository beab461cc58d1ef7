"""DAgger: the learned policy scans, the planner labels its states, the policy learns from them.

The labelled states join the training set, the policy is fine-tuned and scored closed loop,
again.

The one room that joins the others (sim_harness rolls out, training fine-tunes); nothing imports
it but the CLI and its tests.
"""
