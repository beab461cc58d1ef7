"""What several rooms share that is neither the contract nor any one room's own.

Atomic file writes (common.atomic), the Zenoh command-line flags (common.zenoh_flags) and
`KEY=VALUE` settings from the command line (common.settings).

A room of its own because the layering forces it: the rooms that write files (sim_harness,
training, export, client, dagger) and the ones whose commands open Zenoh sessions (service,
client, sim_harness) may not import one another, and contract/ holds the wire only. It imports
the standard library and contract only, so every image can carry it.
"""
