"""hilserve learners package."""
