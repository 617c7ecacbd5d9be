"""Pictures of a field, its plans and its minimally invasive tree, as PNG."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query
from starlette.responses import Response

from core import Cancellation, CostModel, Planner, PlanningError, RoadmapParams, TreeDirection
from core.field.timed import TimeDependentField
from core.paper.figures import draw_field, draw_plans, draw_tree, new_figure, render_png
from service.convert import roadmap_params
from service.problems import ServiceError, query_problem
from service.routes.common import runtime
from service.runtime import Runtime
from service.schemas import RoadmapSpec

router = APIRouter(prefix="/v1/fields/{field_id}", tags=["render"])


def parse_point(text: str | None, name: str) -> list[float] | None:
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise ServiceError(422, "validation_error", "Invalid request",
                           f"{name} must be x,y in metres (e.g. {name}=1.5,2), got {text!r}",
                           f"/{name}") from None
    return [x, y]


@router.get("/render.png", summary="Draw the field, plans and tree",
            response_class=Response,
            responses={200: {"content": {"image/png": {"schema": {
                "type": "string", "format": "binary"}}}, "description": "A PNG picture"}})
async def render(
    field_id: str,
    rt: Runtime = Depends(runtime),
    start: Annotated[str | None, Query(description="x,y in metres: draw plans from here")] = None,
    goal: Annotated[str | None, Query(description="x,y in metres: draw plans to here")] = None,
    overlay: Annotated[Literal["none", "tree"], Query(
        description="tree: the minimally invasive tree from start")] = "none",
    layer: Annotated[Literal["density", "variance", "speed"] | None, Query(
        description="Heat map (default: density, or variance if density is uniform)")] = None,
    samples: Annotated[int | None, Query(ge=2, description="Roadmap samples")] = None,
    seed: Annotated[int, Query(ge=0, le=2**63 - 1, description="Roadmap seed")] = 0,
    refine: Annotated[bool, Query(description="Refine the plans (as plans are by default)")] = True,
    width: Annotated[int, Query(ge=200, le=2400, description="Picture width, px (at most "
                                "max_picture_side; a field too tall for it, or a picture of "
                                "more than max_picture_pixels, is drawn smaller)")] = 800,
    at: Annotated[float | None, Query(ge=-1e12, le=1e12, allow_inf_nan=False, description=(
        "Seconds on a time-dependent field's clock: draw its slice at this time (default its "
        "first time), and plans and tree departing then. A static field accepts and ignores "
        "it, as it does depart_at."))] = None,
) -> Response:
    """The field as a heat map with velocity arrows; with ``start`` and ``goal`` the social
    (solid) and naive (dotted) plans; with ``overlay=tree`` the minimally invasive tree from
    ``start``, coloured by invasiveness per metre.

    The height follows the field's aspect. A width over ``max_picture_side`` is a 422 (the
    client asked for it); a height or pixel count over the limits is not the client's to
    choose, so such a picture is drawn smaller with the same aspect instead. Each tenant has
    ``max_pictures_per_tenant`` pictures drawn at once; the others wait their turn (429 when
    ``max_waiting_pictures_per_tenant`` already wait)."""
    if width > rt.settings.max_picture_side:
        raise ServiceError(422, "validation_error", "Invalid request",
                           f"width is limited to {rt.settings.max_picture_side} px "
                           f"(max_picture_side), got {width}; ask for a narrower picture",
                           "/width", limit="max_picture_side",
                           maximum=rt.settings.max_picture_side, actual=width)
    start_p, goal_p = parse_point(start, "start"), parse_point(goal, "goal")
    if (start_p is None) != (goal_p is None) and overlay != "tree":
        raise ServiceError(422, "validation_error", "Invalid request",
                           "give both start and goal to draw plans", "/goal" if goal_p is None
                           else "/start")
    if overlay == "tree" and start_p is None:
        raise ServiceError(422, "validation_error", "Invalid request",
                           "overlay=tree needs start (the tree's root)", "/start")
    params: RoadmapParams = roadmap_params(RoadmapSpec(samples=samples, seed=seed), rt.settings,
                                           pointer_prefix="")
    cancellation = Cancellation()  # cancelled by the pool if it answers 504
    async with rt.pictures.hold(rt.tenant):
        try:
            picture = await rt.heavy.run(_draw, rt, field_id, params, start_p, goal_p,
                                         overlay, layer, refine, width, cancellation, at,
                                         cancellation=cancellation)
        except PlanningError as exc:
            if exc.parameter not in QUERY_PARAMETERS:
                raise
            raise query_problem(exc) from None
    return Response(picture, media_type="image/png")


#: Roadmap parameters this route takes as query parameters (a plan's body has them under
#: ``/roadmap``).
QUERY_PARAMETERS = ("samples", "seed")


def _draw(rt: Runtime, field_id: str, params: RoadmapParams, start_p, goal_p, overlay: str,
          layer, refine: bool, width: int, cancellation: Cancellation,
          at: float | None = None) -> bytes:
    planner: Planner = rt.planner(field_id, cancellation)
    model = CostModel()
    result = tree = None
    # The slice drawn: a time-dependent field's snapshot at ``at`` (default its first time).
    if isinstance(planner.field, TimeDependentField):
        shown = planner.field.at(planner.field.times[0] if at is None else at)
    else:
        shown, at = planner.field, None
    if start_p is not None and goal_p is not None:
        result = planner.plan(start_p, goal_p, roadmap=params, model=model, refine=refine,
                              depart_at=at)
    if overlay == "tree":
        tree = planner.tree(start_p, TreeDirection.FROM_ROOT, params, model, parameter="start",
                            depart_at=at)
    def compose():
        fig, ax = new_figure(shown, width, max_side_px=rt.settings.max_picture_side,
                             max_pixels=rt.settings.max_picture_pixels)
        draw_field(fig, ax, shown, layer, arrows=tree is None)
        if tree is not None:
            draw_tree(fig, ax, tree)
        if result is not None:
            draw_plans(ax, result.path, result.baseline_path, start_p, goal_p)
            ax.set_title(f"social {result.totals.invasiveness:.2f}, naive "
                         f"{result.baseline.invasiveness:.2f}")
        fig.tight_layout()
        return fig

    return render_png(compose)
