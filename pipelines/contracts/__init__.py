"""The shared vocabulary of d3nav, at the bottom of the import graph.

Errors (:mod:`.errors`), the frame format, token ids and Parquet schema
(:mod:`.schema`), atomic-write and hashing helpers (:mod:`.fsutil`), the camera model
(:mod:`.camera`), sensor streams (:mod:`.streams`) and the semantic classes
(:mod:`.classes`). These modules import nothing else of the project, so the
algorithms in ``autolabel/`` and ``models/`` can use them without knowing the DAG
(``tests/test_layout.py`` holds the rule).
"""
