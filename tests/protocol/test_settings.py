import pytest
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from protocol.errors import UsageError
from protocol.settings import LayeredSettings


class _Demo(LayeredSettings):
    model_config = SettingsConfigDict(env_prefix="DEEPRACING_TEST_", env_nested_delimiter="__", extra="forbid")
    rate: float = Field(default=60.0, gt=0)
    name: str = "a"
    car: str = "0"


def test_layers_flags_beat_env_beat_file_beat_defaults(tmp_path, monkeypatch):
    cfg = tmp_path / "all.toml"
    cfg.write_text('[demo]\nrate = 30.0\nname = "file"\ncar = "7"\n[other]\nrate = 1\n')
    monkeypatch.setenv("DEEPRACING_TEST_NAME", "env")
    s = _Demo.load(cfg, "demo", {"car": "flag"})
    assert (s.rate, s.name, s.car) == (30.0, "env", "flag")
    assert _Demo.load(None, "demo").rate == 60.0


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("c.json", "{", "not valid JSON"),
        ("c.toml", "rate = [", "not valid TOML"),
        ("c.toml", "rate = -1", "rate"),
        ("c.toml", "bogus = 1", "bogus"),
        ("c.json", "[1, 2]", "table/object"),
    ],
)
def test_mistakes_are_one_line_usage_errors(tmp_path, name, text, match):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(UsageError, match=match) as info:
        _Demo.load(p, "demo")
    assert "\n" not in str(info.value)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(UsageError, match="does not exist"):
        _Demo.load(tmp_path / "nope.toml", "demo")


def test_a_validators_message_reaches_the_user_without_pydantics_prefix():
    """``roi: ROI … has aspect …``, not ``roi: Value error, ROI …``: the one line is ours."""
    from pydantic import BaseModel, ValidationError, field_validator

    from protocol.settings import describe_validation_error

    class Box(BaseModel):
        roi: int

        @field_validator("roi")
        @classmethod
        def _even(cls, v: int) -> int:
            if v % 2:
                raise ValueError(f"ROI {v} is odd")
            return v

    with pytest.raises(ValidationError) as odd:
        Box(roi=3)
    assert describe_validation_error(odd.value) == "roi: ROI 3 is odd"
    with pytest.raises(ValidationError) as text:
        Box(roi="x")
    assert describe_validation_error(text.value).startswith("roi: Input should be a valid integer")  # pydantic's own
