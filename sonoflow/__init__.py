"""sonoflow: a deterministic dataflow runtime for robotic ultrasound on Eclipse Zenoh."""

__version__ = "0.1.0"
