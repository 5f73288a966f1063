"""Synthetic coal-gangue belt scenes (rocks, belt, cameras, lighting) for tests and benchmarks."""
