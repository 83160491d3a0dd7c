"""Request bodies of the gateway (pydantic, strict): a goal and a partial parameter set."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model

from shared.params import PARAM_SPECS

STRICT = ConfigDict(allow_inf_nan=False, strict=True, extra="forbid")


def _param_field(spec: Any) -> tuple[Any, Any]:
    kw: dict[str, Any] = {"default": None, "description": f"{spec.doc} [{spec.unit}]" if spec.unit else spec.doc}
    if spec.choices is not None and spec.kind is str:
        typ: Any = Literal[tuple(spec.choices)]  # type: ignore[valid-type]
    elif spec.choices is not None:  # a numeric choice: strict type first (Literal[1, 2] would take 1.0)
        choices = tuple(spec.choices)

        def one_of(value: Any, choices: tuple = choices) -> Any:
            if value not in choices:
                raise ValueError(f"expected one of {list(choices)}")
            return value

        typ = Annotated[spec.kind, AfterValidator(one_of)]
        kw["json_schema_extra"] = {"enum": list(choices)}
    else:
        typ = spec.kind
        if spec.lo is not None:
            kw["ge"] = spec.lo
        if spec.hi is not None:
            kw["le"] = spec.hi
    # default None and a non-optional type: a field may be left out, but an explicit null is an error
    return typ, Field(**kw)


ParamsPatch: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "ParamsPatch",
    __config__=STRICT,
    __doc__="A partial parameter set; generated from shared.params.PARAM_SPECS.",
    **{spec.name: _param_field(spec) for spec in PARAM_SPECS},
)

Coordinate = Annotated[float, Field(ge=-1e6, le=1e6)]


class GoalIn(BaseModel):
    model_config = STRICT
    position: Annotated[
        list[Coordinate], Field(min_length=3, max_length=3, description="[x, y, z] m; a ground robot ignores z")
    ]
    heading: float | None = Field(None, ge=-1e3, le=1e3, description="rad; None: any heading")
    tolerance: float = Field(0.2, gt=0.0, le=1e3, description="m")
