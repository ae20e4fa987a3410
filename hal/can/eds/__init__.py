"""Shipped object dictionaries (EDS) of the simulated drives."""
