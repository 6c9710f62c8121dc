"""slam_service.geometry (DESIGN.md, Layers)."""
