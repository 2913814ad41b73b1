"""Who the caller is: what a client (the web page) needs to offer only what the key's role may do."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from .dependencies import Caller
from .permissions import V1, Role

router = APIRouter(prefix=V1, tags=["auth"])


class Me(BaseModel):
    name: str
    role: Role


@router.get("/me")
async def me(caller: Caller) -> Me:
    """The calling key's name and role."""
    return Me(name=caller.name, role=caller.role)
