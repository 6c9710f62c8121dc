"""slam_service.filters (DESIGN.md, Layers)."""
