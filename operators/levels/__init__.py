"""Vertebral level counting by force-ultrasound fusion (seed ch. 6.2.4-6.3.2)."""
