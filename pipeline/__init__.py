"""From nothing to a scored policy: the closed-loop evaluation and the pipeline commands.

The pipeline generates, trains, exports and evaluates from one recipe file. Each step runs a
`gammapilot` command in its own process, as a user would; this package only orchestrates
them.
"""
