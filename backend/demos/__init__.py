"""Demonstrations: recording one (simulator or teaching mode), collecting a dataset, the demo catalog."""
