"""Monte Carlo campaigns: seeded scenario draws, chunked execution, summaries."""
