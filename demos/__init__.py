"""hilserve demos package."""
