"""Trajectory planning in TFS space."""
