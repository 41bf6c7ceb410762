"""One router per resource; :data:`app.api.api_router` mounts them all under ``/api/v1``."""
