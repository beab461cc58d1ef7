"""Imitation learning for the gamma-probe policy: dataset, network, loss, training, evaluation."""
