"""The client example of docs/clients.md: a plan through the client that openapi-python-client
generates from openapi.json (with client-config.yaml) as ``crowdpath_client``, and ``ok``, a
small helper for callers who prefer an exception to checking every answer's type.

Copy it next to the generated package. Run: ``python client_example.py [BASE_URL]``. The
test suite runs this file against a live server and type-checks it with ``mypy --strict``.
"""

from __future__ import annotations

import sys
from typing import Any, TypeVar

from crowdpath_client import Client
from crowdpath_client.api.fields import upload_field
from crowdpath_client.api.planning import plan
from crowdpath_client.models import FieldUpload, PlanRequest, ProblemCode, ProblemOut
from crowdpath_client.types import Response

T = TypeVar("T")


class ProblemError(Exception):
    """An error answer: its HTTP ``status``, its ``problem`` detail (a typed ProblemOut; None
    only if the answer was not one, e.g. from a proxy in front) and its ``headers``."""

    def __init__(self, response: Response[Any]) -> None:
        self.status = int(response.status_code)
        self.problem = response.parsed if isinstance(response.parsed, ProblemOut) else None
        self.headers = response.headers
        what = (f"{self.problem.code.value}: {self.problem.detail}" if self.problem
                else response.content[:200].decode(errors="replace"))
        super().__init__(f"{self.status} {what}")

    @property
    def retry_after(self) -> float | None:
        """Seconds to wait before retrying (429, 503, 507), if the answer says."""
        value = self.headers.get("Retry-After")
        return float(value) if value is not None else None


def ok(response: Response[T | ProblemOut]) -> T:
    """The typed answer of a ``sync_detailed`` call, or :class:`ProblemError`."""
    parsed = response.parsed
    if response.status_code >= 400 or parsed is None or isinstance(parsed, ProblemOut):
        raise ProblemError(response)
    return parsed


#: The README's lobby: 10 m x 10 m, a dense standing crowd in the middle, a kiosk.
LOBBY = {
    "name": "lobby", "bounds": [0, 0, 10, 10],
    "density": [[0.2, 0.2, 0.2], [0.2, 2.0, 0.2], [0.2, 0.2, 0.2]],
    "velocity_x": [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
    "velocity_y": [[0, 0, 0], [0, 0, 0], [0, 0, 0]],
    "variance": [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]],
    "obstacles": {"type": "Polygon", "coordinates": [[[4, 8], [6, 8], [6, 9], [4, 9], [4, 8]]]},
}


def main(base_url: str) -> None:
    client = Client(base_url=base_url)
    field = ok(upload_field.sync_detailed(client=client, body=FieldUpload.from_dict(LOBBY)))
    request = PlanRequest(start=[1, 5], goal=[9, 5])
    result = ok(plan.sync_detailed(field.id, client=client, body=request))
    print(result.invasiveness, result.naive.invasiveness, result.path[-1])

    try:  # a goal outside the field: a 422 problem, raised
        ok(plan.sync_detailed(field.id, client=client, body=PlanRequest(start=[1, 5],
                                                                         goal=[99, 5])))
    except ProblemError as error:
        assert error.problem is not None and error.problem.code is ProblemCode.OUT_OF_BOUNDS
        print(error.status, error.problem.code.value, error.problem.pointer)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "http://127.0.0.1:8000")
