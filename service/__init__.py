"""The HTTP edge of hks-service (FastAPI): ``create_app(settings)``."""
