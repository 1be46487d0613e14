"""Trajectory store: placeholder until the store work lands."""
