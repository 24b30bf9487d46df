"""protocol/codec_generated.py (checked in) is what protocol.codec renders from the definitions, and
it is what the codec uses: the same bytes as the functions the codec compiles at run time."""

from __future__ import annotations

import pytest

from protocol import codec, codec_generated, definitions, generate
from protocol.messages import message_class


def test_the_checked_in_codec_is_current() -> None:
    assert generate.CODEC_TARGET.read_text() == codec.render_module(), "run `python -m protocol.generate`"


def test_the_codec_uses_the_checked_in_functions() -> None:
    assert codec.STATIC
    for name in definitions.all_types():
        cls = message_class(name)
        assert codec.encoder(cls) is codec_generated.ENCODERS[name]
        assert codec.decoder(name) is codec.decoder(cls) is codec_generated.DECODERS[name]
        assert codec.decoder(definitions.ros1_name(name)) is codec_generated.DECODERS[name]


@pytest.mark.parametrize("name", definitions.all_types())
def test_checked_in_and_compiled_functions_agree(name: str) -> None:
    cls = message_class(name)
    compiled_enc, compiled_dec = codec._build_encoder(cls), codec._build_decoder(cls)
    static_enc, static_dec = codec_generated.ENCODERS[name], codec_generated.DECODERS[name]
    msg = cls()
    payload = compiled_enc(msg)
    assert static_enc(msg) == payload
    assert static_dec(payload) == compiled_dec(payload) == msg
    with pytest.raises(codec.DecodeError):  # a cut payload: both refuse it
        static_dec(payload[:3])


def test_a_module_rendered_from_other_definitions_is_not_used(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codec_generated, "DIGEST", "0" * 64)
    assert codec._install_generated() is False
    monkeypatch.undo()
    assert codec._install_generated() is True
