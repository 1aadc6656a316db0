"""Editing a trained scene by name: remove or keep objects, save the edited scene (`scene_edit.py`), and
`ilov3splat-edit` (`cli.py`)."""
