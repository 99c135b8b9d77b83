"""``/users`` (admin): people, their roles and keys; ``/whoami``: who the caller is signed in as."""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from labd.api.auditing import AUDIT_DETAIL
from labd.api.deps import AccessDep, AdminAccess, CallerDep, ViewerAccess
from labd.api.schemas import ErrorBody, NewKey, UserInfo, UserList, WhoAmI
from labd.state.users import Role, User, Users

router = APIRouter(tags=["users"])

_ERRORS: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "no bearer token"},
    403: {"model": ErrorBody, "description": "a wrong key, or a role below admin (the role needed is named)"},
    503: {"model": ErrorBody, "description": "the state database is not available (the message says why)"},
}


class NewUser(BaseModel):
    """``POST /users``: a person and their role."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="1-32 of a-z 0-9 . _ -, starting with a letter", max_length=32)
    role: Literal["viewer", "operator", "admin"] = Field(
        description="viewer: reads, e-stop; operator: also runs and resets; admin: also users and config"
    )


def _users(access: AccessDep, request: Request) -> Users:
    if access.users is None:
        reason = getattr(request.app.state, "state_error", None) or "the daemon runs without one"
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"users are kept in the state database: {reason}"
        )
    return access.users


def _info(user: User) -> UserInfo:
    return UserInfo.model_validate(user.as_dict())


@router.get(
    "/whoami",
    response_model=WhoAmI,
    dependencies=[ViewerAccess],
    responses=_ERRORS,
    summary="Who the key is signed in as",
)
def whoami(who: CallerDep) -> WhoAmI:
    if who is None:  # api.public_read lets nobody-in-particular read, but nobody has no name
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, detail="not signed in (no bearer token)")
    return WhoAmI(name=who.name, role=who.role.label)


@router.get(
    "/users", response_model=UserList, dependencies=[AdminAccess], responses=_ERRORS, summary="List users"
)
def list_users(access: AccessDep, request: Request) -> UserList:
    return UserList(users=[_info(u) for u in _users(access, request).list()])


@router.post(
    "/users",
    response_model=NewKey,
    status_code=status.HTTP_201_CREATED,
    dependencies=[AdminAccess],
    responses={
        **_ERRORS,
        409: {"model": ErrorBody, "description": "the user exists"},
        422: {"model": ErrorBody, "description": "a bad name or role"},
    },
    summary="Add a user; the answer holds their key, shown this once",
)
async def add_user(access: AccessDep, request: Request, body: NewUser) -> NewKey:
    users = _users(access, request)
    user, key = await run_in_threadpool(users.add, body.name, Role.parse(body.role))  # one scrypt
    request.scope[AUDIT_DETAIL] = f"user {user.name} added as {user.role.label}"
    return NewKey(user=_info(user), key=key)


@router.post(
    "/users/{name}/rotate",
    response_model=NewKey,
    dependencies=[AdminAccess],
    responses={**_ERRORS, 404: {"model": ErrorBody, "description": "no such user"}},
    summary="A new key for the user (the old one stops working; a disabled user is enabled)",
)
async def rotate_user(access: AccessDep, request: Request, name: str) -> NewKey:
    user, key = await run_in_threadpool(_users(access, request).rotate, name)
    request.scope[AUDIT_DETAIL] = f"user {user.name}: new key"
    return NewKey(user=_info(user), key=key)


@router.post(
    "/users/{name}/disable",
    response_model=UserInfo,
    dependencies=[AdminAccess],
    responses={**_ERRORS, 404: {"model": ErrorBody, "description": "no such user"}},
    summary="Disable the user: their key stops working at once",
)
def disable_user(access: AccessDep, request: Request, name: str) -> UserInfo:
    user = _users(access, request).disable(name)
    request.scope[AUDIT_DETAIL] = f"user {user.name} disabled"
    return _info(user)
