"""slam_service.eval (DESIGN.md, Layers)."""
