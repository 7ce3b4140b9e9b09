"""Per-camera suture line and marker tracking (the Martell et al. 2011 pipeline, made fast and robust).

Public API: :class:`mono_core.tracker.SutureTracker`, :class:`~mono_core.tracker.TrackerConfig`,
:class:`~mono_core.tracker.MonoObservation`; :mod:`mono_core.strain` (``Tare``, ``visible_strain``,
``VisibleStrainMeter``). Conventions: ``docs/conventions.md``.
"""
