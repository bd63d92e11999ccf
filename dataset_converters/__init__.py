"""Converters from public robot-navigation datasets to LeRobotDataset v3 (one module per source format).

``writer`` holds the shared writing / resume / summary code; ``vlnce`` (R2R-CE, RxR-CE), ``quard``,
``mobilevla_cot`` and ``navila`` the formats; ``cot_engine`` the teacher-VLM CoT data engine.
CLI: ``python -m dataset_converters <format> --src ... --root ... --repo-id ...``.
"""
