"""Time integration: splitting steps, exponential gates, Euler-Maruyama, counter-based RNG, status codes."""
