import pytest
import torch

from momoprt_torch.checks import ShapeError, check_shape, check_tensor


def test_named_sizes_must_agree():
    sizes = check_shape(torch.zeros(2, 5, 3), ("B", "V", 3), "vertices")
    assert sizes == {"B": 2, "V": 5}
    with pytest.raises(ShapeError, match=r"vertices: expected shape \(B, V, 3\) with V=5"):
        check_shape(torch.zeros(2, 4, 3), ("B", "V", 3), "vertices", sizes)
    with pytest.raises(ShapeError, match=r"expected shape \(B, V, 3\), got \(2, 4\)"):
        check_shape(torch.zeros(2, 4), ("B", "V", 3), "vertices")
    check_shape(torch.zeros(7, 2, 9, 3), ("...", "K", 3), "light")


def test_finite_and_dtype():
    with pytest.raises(ValueError, match="1 NaN/inf"):
        check_tensor(torch.tensor([1.0, float("inf")]), (2,), "x")
    with pytest.raises(TypeError, match="floating"):
        check_tensor(torch.tensor([1, 2]), (2,), "x")
    with pytest.raises(TypeError, match="torch.Tensor"):
        check_shape([1, 2], (2,), "x")


def test_numbers_keys_unit_vectors_and_tensors():
    from momoprt_torch.checks import as_tensor, check_keys, check_number, check_unit_vectors, tensor_checksum

    assert check_number(3, "n", minimum=1, integer=True) == 3
    assert check_number(None, "x", allow_none=True) is None
    for bad, err in ((float("nan"), ValueError), (0.0, ValueError), ("1", TypeError), (True, TypeError)):
        with pytest.raises(err, match="x: expected a number > 0"):
            check_number(bad, "x", minimum=0, strict=True)
    with pytest.raises(TypeError, match="n: expected an int"):
        check_number(2.5, "n", integer=True)
    with pytest.raises(ValueError, match=r"opts: unknown option\(s\) \['b'\]; expected keys from \['a'\]"):
        check_keys({"a": 1, "b": 2}, ["a"], "opts")
    n = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    check_unit_vectors(n, "normals")
    n[2] = 0.0
    n[4, 1] = float("nan")
    with pytest.raises(ValueError,
                       match=r"normals: expected unit vectors, found 2 .*1 NaN/inf, 1 \(near\) zero; "
                                         r"first at index \(2,\)"):
        check_unit_vectors(n, "normals")
    assert torch.equal(as_tensor([1, 2], "c", torch.float32), torch.tensor([1.0, 2.0]))
    with pytest.raises(TypeError, match="c: expected a torch.Tensor"):
        as_tensor("abc", "c")
    a = {"x": torch.arange(4.0), "y": torch.zeros(2, dtype=torch.int64)}
    b = {"x": torch.tensor([0.0, 1, 2, 3.0000002]), "y": a["y"]}
    assert tensor_checksum(a) == tensor_checksum(dict(a)) != tensor_checksum(b)


def test_check_finite_fast_path_is_exact():
    # the check sums first: a finite tensor whose sum overflows must pass, one inf among many must not
    check_tensor(torch.full((4,), 3e38), (4,), "x")
    x = torch.zeros(10**5)
    x[-1] = float("-inf")
    with pytest.raises(ValueError, match="x: expected finite values, found 1 NaN/inf"):
        check_tensor(x, (None,), "x")
