"""The dataset format: layout, writing, statistics, windows, labels, reading, validation,
the card and publishing, one module per concern.

A dataset folder (names in :mod:`pipelines.dataset.layout`)::

    README.md                               the card (YAML front matter with configs / data_files)
    data/<split>-NNNNN-of-NNNNN.parquet     frame rows (pipelines.contracts.schema.frame_schema)
    labels/<split>-NNNNN-of-NNNNN.parquet   optional ``labels`` config (labels_schema)
    meta/info.json   meta/stats.json   meta/recordings.parquet
    meta/trajectory_templates.parquet   meta/windows.parquet   meta/build.json (with the card)

This file stays light (no imports): ``models/`` reads datasets through
:mod:`pipelines.dataset.reader`, which imports only the contracts, the layout and the
token cache.
"""
