"""Autonomous spinal-injection guidance (seed ch. 6.2.3, Fig. 4.4): count, return, servo, sagittal sweeps."""
