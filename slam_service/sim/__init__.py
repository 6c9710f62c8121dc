"""slam_service.sim (DESIGN.md, Layers)."""
