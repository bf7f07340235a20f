"""Tasks, analytic dynamics and the TorchRL model-based env."""
