"""Packaging: the Blender extension zip (`build_extension`)."""
