"""Typed FastAPI dependencies shared by every feature package."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request, WebSocket
from sqlalchemy.orm import Session

from app.services import Services


# async although it awaits nothing: FastAPI runs a plain ``def`` dependency on the threadpool,
# a thread hop on every request for one attribute read.
async def get_services(request: Request = None, websocket: WebSocket = None) -> Services:  # type: ignore[assignment]
    connection = request if request is not None else websocket
    return connection.app.state.services


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    """One unit of work per request: committed when the endpoint returns, rolled back on error."""
    with services.db.unit_of_work() as session:
        yield session


# scope="function": commit before the response is sent, so a client that got its answer can
# read what it wrote.
SessionDep = Annotated[Session, Depends(get_session, scope="function")]
