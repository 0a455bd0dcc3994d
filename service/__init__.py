"""hilserve service package."""
