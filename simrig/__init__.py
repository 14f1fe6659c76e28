"""Simulated robotic-ultrasound rig: parametric patient, ultrasound emulator, robot and contact."""
