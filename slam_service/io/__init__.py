"""slam_service.io (DESIGN.md, Layers)."""
