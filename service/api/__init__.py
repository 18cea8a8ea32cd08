"""HTTP layer: schemas, dependencies, routes, middleware and error handlers."""
