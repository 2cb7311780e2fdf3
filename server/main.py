"""Entry for uvicorn (``huge serve``): the app built from the HUGE_ settings of this process."""

from server.app import create_app


def app_factory():
    return create_app()
