"""What the operator sees: live sensor sources, the viser 3D view, plotly figures, result tables."""
