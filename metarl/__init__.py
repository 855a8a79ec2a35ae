"""metarl: fast and optimal adaptive tracking control with TorchRL."""

__version__ = "0.1.0"
