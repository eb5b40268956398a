"""Private helpers: input checks, seeds, sparse index helpers."""
