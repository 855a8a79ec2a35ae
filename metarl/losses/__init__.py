"""Losses of metarl as TorchRL LossModules."""
