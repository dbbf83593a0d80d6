"""Recording sources: one reader per layout, all implementing :class:`~.base.Recording`.

``pipelines.sources.spec.open_recording("kitti:sequences/06")`` parses a spec and opens
the reader it names. Each reader module declares its kind (``KIND``, a
:class:`~.base.SourceKind`: spec form, parameters, opener, licence, citation, the card's
words); :mod:`.kinds` finds the reader modules by walking this package and answers
``source_kind(name)``. A new source is its reader module plus its test.
Readers import OpenCV only when they decode, so the table is cheap to load.

Modules below the readers: :mod:`.base` (the interface and the declaration),
:mod:`.paths` (containment), :mod:`.images` (PNG / image helpers), :mod:`.calib`,
:mod:`.sensors_csv`.

This package imports nothing itself: importing one reader does not load the others.
"""
