"""The simulated subject's anatomy, split by concern.

``tissues`` (the acoustic table), ``population`` (what varies between subjects and how much),
``vertebra`` (bone and canal shapes per level), ``soft_tissue`` (skin, fat, fascia, muscle
compartments), ``primitives`` (the culled, vectorised inside-tests that label a frame).
``simrig.patient.Patient`` assembles them.
"""
