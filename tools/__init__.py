"""voronav tools: CLI orchestrator, plots, benchmarks, experiments."""
