"""Imitation learning: dataset reader, policy network, hybrid loss, training, open-loop eval."""
