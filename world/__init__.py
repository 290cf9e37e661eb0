"""voronav world: map, geometry, scenarios, corridors; shared by every process."""
