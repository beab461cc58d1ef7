"""Imitation learning: dataset reader, policy network, hybrid loss, training loop, open-loop evaluation.
"""
