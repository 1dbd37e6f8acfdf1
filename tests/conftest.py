"""Shared, small and fast fixtures. Package-specific fixtures live in their own test modules."""
