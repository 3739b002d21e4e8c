"""
Property tests (hypothesis): any parameter value and any scan end in a result or one error.

Parameter loading either gives validated values or a ParameterError of one short line naming
the parameter; scan conversion either gives finite points or a ScanRejected with a known
reason; the Mapper never raises on such scans or on non-finite odometry. Derandomized and
without an example database, so each run tries the same cases.
"""

import math

from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
from slam_py.core.mapper import Mapper
from slam_py.core.scan import (
    REJECT_BAD_ANGLES, REJECT_BAD_INCREMENT, REJECT_BAD_LIMITS, REJECT_BEAM_COUNT,
    REJECT_NO_VALID_BEAM, scan_to_points, ScanGeometry, ScanRejected)
from slam_py.params import (
    make_params, ParameterError, parse_parameter_document, SlamParams, SPECS)
import yaml

SETTINGS = settings(max_examples=300, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
REASONS = {REJECT_BAD_ANGLES, REJECT_BAD_INCREMENT, REJECT_BAD_LIMITS, REJECT_BEAM_COUNT,
           REJECT_NO_VALID_BEAM}

scalars = (st.none() | st.booleans() | st.integers(-2**70, 2**70)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=300))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=8)
                      | st.dictionaries(st.text(max_size=5), inner, max_size=4), max_leaves=30)


@SETTINGS
@given(spec=st.sampled_from(SPECS), value=values)
def test_any_value_is_accepted_or_refused_in_one_line(spec, value):
    """Any YAML value for any parameter: validated, or one short line naming it."""
    text = yaml.safe_dump({'slam_toolbox': {'ros__parameters': {spec.name: value}}})
    document = yaml.safe_load(text)
    try:
        params = make_params(parse_parameter_document(document, source='p.yaml'),
                             source='p.yaml')
    except ParameterError as err:
        message = str(err)
        assert message.startswith('p.yaml: ') and '\n' not in message
        assert len(message) < 600
        assert f"'{spec.name}'" in message or 'must be' in message or 'section' in message
        return
    got = getattr(params, spec.name)
    if isinstance(value, dict):  # a mapping becomes dotted names, not this parameter
        assert got == spec.default or spec.name in {f'{spec.name}.{k}' for k in value}
        return
    assert isinstance(got, spec.kind)
    if spec.kind is float:
        assert math.isfinite(got) or spec.low is None
    if spec.low is not None and spec.high is not None:
        assert spec.low <= got <= spec.high


@SETTINGS
@given(values=st.dictionaries(st.sampled_from([s.name for s in SPECS]), values, max_size=6))
def test_any_set_of_values_is_accepted_or_refused(values):
    """Several values at once: SlamParams, or one ParameterError listing the problems."""
    try:
        params = make_params(values, source='p.yaml')
    except ParameterError as err:
        assert '\n' not in str(err)
        return
    assert isinstance(params, SlamParams)


finite = st.floats(-1e6, 1e6, allow_nan=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
geometries = st.builds(ScanGeometry, angle_min=finite | any_float,
                       angle_increment=st.floats(-0.1, 0.1) | any_float,
                       range_min=st.floats(-1, 5) | any_float,
                       range_max=st.floats(0, 100) | any_float,
                       angle_max=st.none() | finite | any_float)


@SETTINGS
@given(ranges=st.lists(any_float | st.floats(0, 40), max_size=1500), geometry=geometries)
def test_any_scan_gives_finite_points_or_a_reason(ranges, geometry):
    """Any ranges and geometry: finite points, or ScanRejected with a known reason."""
    try:
        scan = scan_to_points(np.array(ranges, dtype=float), geometry)
    except ScanRejected as err:
        assert err.reason in REASONS
        return
    assert np.all(np.isfinite(scan.hits)) and np.all(np.isfinite(scan.free_ends))
    assert len(scan.hits) + len(scan.free_ends) + scan.n_invalid == len(ranges)


@settings(max_examples=100, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(scans=st.lists(st.tuples(st.lists(any_float | st.floats(0.5, 8.0), min_size=1,
                                         max_size=360),
                                st.lists(st.sampled_from([math.nan, math.inf, -math.inf])
                                         | st.floats(-5, 5), min_size=3, max_size=3),
                                any_float | st.floats(0, 100)),
                      min_size=1, max_size=6))
def test_the_mapper_never_raises_on_bad_scans_or_odometry(scans):
    """
    Scans, odometry and stamps with NaN and inf are skipped with a reason, never raise.

    Odometry stays within metres here: a jump of 1e6 m between two scans makes GTSAM's
    iSAM2 report an indeterminate system (a known limit, not a bad-input case).
    """
    mapper = Mapper(SlamParams())
    for ranges, odom, stamp in scans:
        n = len(ranges)
        geometry = ScanGeometry(-math.pi, 2 * math.pi / n, 0.1, 10.0)
        result = mapper.process_ranges(np.array(ranges), geometry, np.array(odom), stamp)
        assert result.accepted or result.reason
        if not (math.isfinite(stamp) and all(math.isfinite(v) for v in odom)):
            assert not result.accepted
    assert all(np.all(np.isfinite(node.pose)) for node in mapper.nodes)
