import json

import pytest
import zenoh
from pydantic import ValidationError

from protocol.zenoh_config import ZenohSettings


def test_settings_produce_a_config_zenoh_accepts():
    s = ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"])
    cfg = json.loads(s.to_json5())
    assert cfg["scouting"]["multicast"]["enabled"] is False
    zenoh.Config.from_json5(s.to_json5())


def test_bad_endpoint_is_named():
    with pytest.raises(ValidationError, match=r"127\.0\.0\.1:7447"):
        ZenohSettings(connect=["127.0.0.1:7447"])
