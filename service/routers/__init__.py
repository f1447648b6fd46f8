"""One router per resource: estimates, feeders, and the operational endpoints."""
