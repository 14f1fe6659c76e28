"""Bridges to real devices: each stands in for a simulated operator by editing one entry of a flow."""
