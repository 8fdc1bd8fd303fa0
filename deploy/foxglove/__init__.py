"""Foxglove: the scene (:mod:`deploy.foxglove.scene`), its JSON schemas (``schemas/``, made by
:mod:`deploy.foxglove.gen_schemas`) and the shipped layout (``formation_layout.json``). docs/foxglove.md."""
