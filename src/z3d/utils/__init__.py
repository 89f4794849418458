"""Small shared helpers: shape checking, seeding, atomic file writes."""
