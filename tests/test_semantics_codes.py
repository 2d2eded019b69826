"""Instance codes: the codebook's spread, encoding and the decoding rule."""
from __future__ import annotations

import pytest
import torch

from stamics_warp.semantics.codes import InstanceCodes, codebook


def test_codebook_rows_are_unit_and_spread():
    codes = codebook(512, 16)
    assert codes.shape == (512, 16)
    torch.testing.assert_close(codes.norm(dim=1), torch.ones(512))
    # the first 2C are the signed basis: orthogonal or opposite
    torch.testing.assert_close(codes[:16], torch.eye(16))
    torch.testing.assert_close(codes[16:32], -torch.eye(16))
    for k, bound in ((32, 1e-6), (256, 0.6), (512, 0.65)):
        cos = codes[:k] @ codes[:k].T
        cos.fill_diagonal_(-2.0)
        assert float(cos.max()) <= bound, (k, float(cos.max()))
    # prefixes agree, whatever the size asked for
    torch.testing.assert_close(codebook(40, 16), codes[:40])
    with pytest.raises(ValueError, match="channel"):
        codebook(4, 0)


def test_encode_decode_round_trip_and_order_of_appearance():
    codes = InstanceCodes(8)
    codes.add([7, 3, 7, 0, 12])  # 0 is no instance
    assert codes.ids == [7, 3, 12]
    ids = torch.tensor([[0, 7, 3], [12, 12, 0]])
    enc = codes.encode(ids)  # [2, 3, 8]
    assert enc.shape == (2, 3, 8)
    torch.testing.assert_close(enc[0, 0], torch.zeros(8))  # no target: the zero code
    torch.testing.assert_close(enc[0, 1], codes.code(7))
    assert torch.equal(codes.decode(enc), ids)
    with pytest.raises(ValueError, match="without a code"):
        codes.encode(torch.tensor([5]))


def test_decoding_takes_the_code_carried_most_and_at_least_min_dot():
    codes = InstanceCodes(8, min_dot=0.5)
    codes.add([1, 2, 3])
    a, b = codes.code(1), codes.code(2)
    assert int(codes.decode(0.7 * a + 0.3 * b)) == 1  # a blend at an edge: its majority
    assert int(codes.decode(0.3 * a + 0.7 * b)) == 2
    assert int(codes.decode(0.45 * a)) == 0  # less than half a code: nobody's
    assert int(codes.decode(torch.zeros(8))) == 0
    codes.retire(2)  # merged into another id: never decoded again
    assert int(codes.decode(b)) == 0
    with pytest.raises(ValueError, match="channels"):
        codes.decode(torch.zeros(3, 4))


def test_state_dict_round_trip():
    codes = InstanceCodes(16, min_dot=0.6)
    codes.add([4, 9, 2])
    codes.retire(9)
    back = InstanceCodes.from_state_dict(codes.state_dict())
    assert back.ids == codes.ids and back.retired == {9} and back.min_dot == 0.6
    torch.testing.assert_close(back.code(2), codes.code(2))
