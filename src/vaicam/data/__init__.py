"""Datasets on disk: episode files with units in the schema, manifests, and the protocols."""
