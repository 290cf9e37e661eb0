"""voronav agent: one robot's brain (lattice, planner, BVC, replanning, corridor client)."""
