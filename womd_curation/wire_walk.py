"""The compiled kernel of `womd_curation.decode_wire`: one walk over a Scenario's wire bytes.

`walk(buf, with_map, fill, sc, *outputs)` reads the record field by field, by tag, through
every message the project decodes (Scenario, Track, ObjectState, MapFeature and its members,
MapPoint, DynamicMapState, TrafficSignalLaneState, RequiredPrediction); every other field is
skipped by its wire type. With `fill` False it only counts (into `sc`, the outputs may be
empty); with `fill` True it writes into outputs of the counted sizes. 64-bit values are
assembled as int64 and 32-bit ones as uint32 from their little-endian bytes (the caller
reinterprets them as float64 / float32). A position of -1 returned anywhere means "decline":
`sc[STATUS]` is set and the caller takes the reference path.

Protobuf semantics kept: the last occurrence of an optional scalar wins, sub-messages that
occur twice merge, packed and unpacked repeated scalars both append, a known field with an
unexpected wire type is an unknown field, int32 values are the low 32 bits of the varint.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from womd_curation.wire_primitives import (
    _LAYOUT, _MAX_FIELDS, _SLOTS, _canonical_point, _canonical_state, _close_layout, _enum,
    _field_matches, _fill, _i64, _key, _kind_of, _learn, _match, _packed, _sub, _u32, _varint,
    _zero_state)

# Counter / scalar slots of `sc`.
(NTS, NTRACK, NSTATE, NTTP, NOOI, NFEAT, NPT, NENTRY, NEXIT, NSTOPL, NSIG, NDYN, ID_START,
 ID_END, CURRENT, SDC, STATUS, NSC) = range(18)
# Message types on the walk's stack.
(SCENARIO, TRACK, STATE, FEATURE, LANE, ROAD_LINE, ROAD_EDGE, STOP_SIGN, POLYGON, POINT,
 DYNAMIC, LANE_STATE, SIGNAL_POINT, PREDICTION) = range(14)
# FeatureKind code of a MapFeature member -> the member's message type.
_MEMBER = (-1, LANE, ROAD_LINE, ROAD_EDGE, STOP_SIGN, POLYGON, POLYGON, POLYGON)
_MAX_DEPTH = 8
# The key byte of each ObjectState value a run's plan writes: center_x..z, length..velocity_y.
_STATE_KEY = (0x11, 0x19, 0x21, 0x2D, 0x35, 0x3D, 0x45, 0x4D, 0x55)
@njit(cache=True)
def walk(buf, with_map, fill, sc, stamps, tracks, st64, st32, st8, ttp, ooi, feats, pts, entry,
         exits, stopl, sigi, sigp):
    """Walk one Scenario; sc[STATUS] = 1 when declined (see the module docstring).

    One loop over the fields of the message on top of an explicit stack (no calls in the
    loop: a compiled call per point or state would cost more than reading it). `row` is the
    output row the innermost message writes (track, state, feature, point, lane state or
    prediction), `track` and `feat` those of the enclosing track and feature.
    """
    kind_at = np.zeros(_MAX_DEPTH, np.int64)
    stop_at = np.zeros(_MAX_DEPTH, np.int64)
    row_at = np.zeros(_MAX_DEPTH, np.int64)
    depth, pos = 0, 0
    kind_at[0], stop_at[0] = SCENARIO, len(buf)
    track = feat = step = 0
    member = 0  # FeatureKind of the current feature's oneof member (0: none yet)
    stop_row = -1  # the current stop sign's position row (-1: none yet)
    lay = np.zeros((3, _SLOTS, _LAYOUT), np.int64)
    learned = np.zeros(3, np.int64)  # layouts learned so far, per type
    cur = np.zeros(_LAYOUT, np.int64)
    plan = np.zeros((4, _MAX_FIELDS), np.int64)  # the plan of a run's layout
    po, pt, pk, pv = plan[0], plan[1], plan[2], plan[3]
    dst = np.full(13, -1, np.int64)
    valid_len = 1
    learning = False
    learn_t = learn_start = 0
    ok = True
    while ok:
        lim = stop_at[depth]
        if pos >= lim:
            if pos != lim or depth == 0:
                ok = pos == lim
                break
            if learning and cur[1]:  # the message just read: its layout, learned
                _close_layout(cur, lim - learn_start)
                slot = learned[learn_t] % _SLOTS
                learned[learn_t] += 1
                lay[learn_t, slot] = cur
            learning = False
            depth -= 1
            continue
        key_at = pos
        num, wire, pos = _key(buf, pos, lim)
        if pos < 0:
            ok = False
            break
        m, row = kind_at[depth], row_at[depth]
        if learning:  # a learnable layout: no sub-messages, at most _MAX_FIELDS fields
            learning = _learn(cur, buf, key_at, pos, learn_start)
        if wire == 1 or wire == 5:
            width = 8 if wire == 1 else 4
            if pos + width > lim:
                ok = False
                break
            if wire == 1:
                if m == STATE and 2 <= num <= 4:
                    if fill:
                        st64[num - 2, row] = _i64(buf, pos)
                elif m == POINT and num <= 3:
                    if fill:
                        pts[row, num - 1] = _i64(buf, pos)
                elif m == SIGNAL_POINT and num <= 3:
                    if fill:
                        sigp[row, num - 1] = _i64(buf, pos)
                elif m == SCENARIO and num == 1:
                    if fill:
                        stamps[sc[NTS]] = _i64(buf, pos)
                    sc[NTS] += 1
                elif m == LANE and num == 1 and fill:
                    feats[feat, 3] = _i64(buf, pos)
            elif m == STATE and 5 <= num <= 10 and fill:
                st32[num - 5, row] = _u32(buf, pos)
            pos += width
        elif wire == 0:
            v, pos = _varint(buf, pos, lim)
            if pos < 0:
                ok = False
            elif m == STATE:
                if num == 11 and fill:
                    st8[row] = 1 if v != 0 else 0
            elif m == TRACK:
                if num == 2:
                    v = _enum(v, 4)
                    ok = v >= 0
                if num <= 2 and fill:
                    tracks[row, num - 1] = np.int64(np.int32(v))
            elif m == SCENARIO:
                if num == 6 or num == 10:
                    sc[SDC if num == 6 else CURRENT] = np.int64(np.int32(v))
                elif num == 4:
                    if fill:
                        ooi[sc[NOOI]] = np.int64(np.int32(v))
                    sc[NOOI] += 1
            elif m == FEATURE:
                if num == 1 and fill:
                    feats[row, 0] = v
            elif m == LANE:
                if num == 2:
                    v = _enum(v, 3)
                    ok = v >= 0
                    if fill:
                        feats[feat, 2] = v
                elif num == 3 and fill:
                    feats[feat, 4] = 1 if v != 0 else 0
                elif num == 9 or num == 10:
                    slot = NENTRY if num == 9 else NEXIT
                    if fill and num == 9:
                        entry[sc[slot]] = v
                        feats[feat, 6] += 1
                    elif fill:
                        exits[sc[slot]] = v
                        feats[feat, 7] += 1
                    sc[slot] += 1
            elif m == ROAD_LINE or m == ROAD_EDGE:
                if num == 1:
                    v = _enum(v, 8 if m == ROAD_LINE else 2)
                    ok = v >= 0
                    if fill:
                        feats[feat, 2] = v
            elif m == STOP_SIGN:
                if num == 1:
                    if fill:
                        stopl[sc[NSTOPL]] = v
                        feats[feat, 8] += 1
                    sc[NSTOPL] += 1
            elif m == LANE_STATE:
                if num == 2:
                    v = _enum(v, 8)
                    ok = v >= 0
                if num <= 2 and fill:
                    sigi[row, num] = v
            elif m == PREDICTION:
                if num == 2:
                    v = _enum(v, 2)
                    ok = v >= 0
                if num <= 2 and fill:
                    ttp[row, num - 1] = np.int64(np.int32(v))
        elif wire == 2:
            kend = pos
            start, sub = _sub(buf, pos, lim)
            if sub < 0:
                ok = False
                break
            pos = sub
            child, child_row = -1, 0
            if m == TRACK:
                if num == 3:
                    child, child_row = STATE, sc[NSTATE]
                    sc[NSTATE] += 1
                    if fill:
                        _zero_state(st64, st32, st8, child_row)
                        tracks[track, 2] += 1
            elif m == POINT or m == STATE or m == SIGNAL_POINT:
                pass  # an unknown length-delimited field
            elif m == LANE or m == ROAD_LINE or m == ROAD_EDGE or m == POLYGON:
                if num == (8 if m == LANE else 1 if m == POLYGON else 2):
                    child, child_row = POINT, sc[NPT]
                    sc[NPT] += 1
                    if fill:
                        pts[child_row, 0] = pts[child_row, 1] = pts[child_row, 2] = 0
                        feats[feat, 5] += 1
                elif m == LANE and (num == 9 or num == 10):
                    slot = NENTRY if num == 9 else NEXIT
                    k0 = sc[slot]
                    if num == 9:
                        ok, sc[slot] = _packed(buf, start, sub, fill, entry, k0, False)
                    else:
                        ok, sc[slot] = _packed(buf, start, sub, fill, exits, k0, False)
                    if fill:
                        feats[feat, 6 if num == 9 else 7] += sc[slot] - k0
            elif m == FEATURE:
                k = _kind_of(num)
                if k:
                    ok = member == 0 or member == k  # two oneof members: declined
                    member = k
                    if fill:
                        feats[feat, 1] = k
                    if with_map:
                        child, child_row = _MEMBER[k], row
            elif m == STOP_SIGN:
                if num == 2:
                    if stop_row < 0:
                        stop_row = sc[NPT]
                        sc[NPT] += 1
                        if fill:
                            pts[stop_row, 0] = pts[stop_row, 1] = pts[stop_row, 2] = 0
                            feats[feat, 5] += 1
                    child, child_row = POINT, stop_row
                elif num == 1:
                    k0 = sc[NSTOPL]
                    ok, sc[NSTOPL] = _packed(buf, start, sub, fill, stopl, k0, False)
                    if fill:
                        feats[feat, 8] += sc[NSTOPL] - k0
            elif m == DYNAMIC:
                if num == 1:
                    child, child_row = LANE_STATE, sc[NSIG]
                    sc[NSIG] += 1
                    if fill:
                        sigi[child_row, 0], sigi[child_row, 1], sigi[child_row, 2] = step, 0, 0
                        sigp[child_row, 0] = sigp[child_row, 1] = sigp[child_row, 2] = 0
            elif m == LANE_STATE:
                if num == 3:
                    child, child_row = SIGNAL_POINT, row
            elif m == SCENARIO:
                if num == 2:
                    child = TRACK
                    track = child_row = sc[NTRACK]
                    sc[NTRACK] += 1
                    if fill:
                        tracks[track, 0] = tracks[track, 1] = tracks[track, 2] = 0
                elif num == 8:
                    child = FEATURE
                    feat = child_row = sc[NFEAT]
                    sc[NFEAT] += 1
                    member, stop_row = 0, -1
                    if fill:
                        for j in range(9):
                            feats[feat, j] = 0
                elif num == 7:
                    step = sc[NDYN]
                    sc[NDYN] += 1
                    if with_map:
                        child = DYNAMIC
                elif num == 11:
                    child, child_row = PREDICTION, sc[NTTP]
                    sc[NTTP] += 1
                    if fill:
                        ttp[child_row, 0] = ttp[child_row, 1] = 0
                elif num == 5:
                    sc[ID_START], sc[ID_END] = start, sub
                elif num == 1:  # timestamps_seconds, packed
                    if (sub - start) % 8:
                        ok = False
                    else:
                        for p in range(start, sub, 8):
                            if fill:
                                stamps[sc[NTS]] = _i64(buf, p)
                            sc[NTS] += 1
                elif num == 4:
                    ok, sc[NOOI] = _packed(buf, start, sub, fill, ooi, sc[NOOI], True)
            if child == STATE or child == POINT or child == SIGNAL_POINT:
                # No counts inside: the counting pass skips them, the filling pass reads
                # them by a learned layout when one fits, else walks them (and learns).
                t = 0 if child == STATE else 1 if child == POINT else 2
                slot = _match(lay, t, buf, start, sub - start) if fill else -1
                if not fill:
                    child = -1
                elif slot >= 0:
                    child = -1
                    _fill(lay, t, slot, buf, start, child_row, st64, st32, st8, pts, sigp)
                    # A run of the same repeated field (a track's states, a polyline's
                    # points): read while the next one has the same one-byte key, a one-byte
                    # length and a learned layout, with the bookkeeping of the general path.
                    kb = buf[key_at]
                    run = kend - key_at == 1 and (t == 0 or (t == 1 and m != STOP_SIGN))
                    # The layout as a plan: per field its offset, key, key and value
                    # length (po, pt, pk, pv); per output value (dst: 0-2 st64, 3-8 st32,
                    # 9 st8, 10-12 pts) the offset of its bytes, -1 where the layout has
                    # none (the default, 0). A later field of the same number overwrites an
                    # earlier one: the last one wins.
                    pn = lay[t, slot, 1] if run else -1
                    plen = lay[t, slot, 0]
                    for k in range(13):
                        dst[k] = -1
                    simple = run and lay[t, slot, 2] == 1
                    for j in range(pn):
                        tag, kl = lay[t, slot, 4 + 4 * j], lay[t, slot, 5 + 4 * j]
                        vl = lay[t, slot, 6 + 4 * j]
                        f, w = tag >> 3, tag & 7
                        po[j], pt[j], pk[j], pv[j] = lay[t, slot, 3 + 4 * j], tag, kl, vl
                        if kl != 1:
                            continue
                        d = -1
                        if t == 0 and ((w == 1 and 2 <= f <= 4) or (w == 5 and 5 <= f <= 10)):
                            d = f - 2
                        elif t == 0 and w == 0 and f == 11:
                            d, valid_len = 9, vl
                        elif t == 1 and w == 1 and f <= 3:
                            d = 9 + f
                        if d >= 0:
                            dst[d] = po[j] + 1
                    # By destination: every field of a simple layout is a distinct output
                    # value, whose key the destination fixes; the check and the read then
                    # go destination by destination with no loop over the plan.
                    bydest = simple and pn == 13 - np.sum(dst < 0)
                    if simple:  # pv: the mask of a one-byte varint's continuation bit
                        for j in range(pn):
                            pv[j] = 0x80 if (pt[j] & 7) == 0 else 0
                    while run and pos + 1 < lim and buf[pos] == kb and buf[pos + 1] < 0x80:
                        start = pos + 2
                        sub = start + np.int64(buf[pos + 1])
                        if sub > lim:
                            break
                        if t == 0 and _canonical_state(buf, start, sub - start):
                            child_row = sc[NSTATE]
                            sc[NSTATE] += 1
                            tracks[track, 2] += 1
                            for j in range(3):  # inline: helpers taking arrays cost more
                                st64[j, child_row] = _i64(buf, start + 1 + 9 * j)
                            for j in range(6):
                                st32[j, child_row] = _u32(buf, start + 28 + 5 * j)
                            st8[child_row] = 1 if buf[start + 58] != 0 else 0
                            pos = sub
                            continue
                        if t == 1 and _canonical_point(buf, start, sub - start):
                            child_row = sc[NPT]
                            sc[NPT] += 1
                            feats[feat, 5] += 1
                            for j in range(3):
                                pts[child_row, j] = _i64(buf, start + 1 + 9 * j)
                            pos = sub
                            continue
                        if pn >= 0 and sub - start == plen:
                            # Checked by the plan's fields, or (by destination) while read: a
                            # row that fails is not counted, the paths below write it again.
                            bad = 0
                            if not bydest and simple:  # one byte per field, no branch
                                for j in range(pn):
                                    o = start + po[j]
                                    bad |= (np.int64(buf[o]) ^ pt[j]) | (
                                        np.int64(buf[o + 1]) & pv[j])
                            elif not bydest:
                                for j in range(pn):
                                    if not _field_matches(buf, start + po[j], pt[j], pk[j],
                                                          pv[j]):
                                        bad = 1
                                        break
                            if bad == 0 and t == 0:
                                row = sc[NSTATE]
                                for k in range(9):
                                    o = start + dst[k]
                                    if o < start:
                                        v = 0
                                    elif k < 3:
                                        v = _i64(buf, o)
                                    else:
                                        v = np.int64(_u32(buf, o))
                                    if bydest and o >= start:
                                        bad |= np.int64(buf[o - 1]) ^ _STATE_KEY[k]
                                    if k < 3:
                                        st64[k, row] = v
                                    else:
                                        st32[k - 3, row] = np.uint32(v)
                                o = start + dst[9]
                                v = 0
                                if o >= start:
                                    v, _ = _varint(buf, o, o + valid_len)
                                    if bydest:
                                        bad |= (np.int64(buf[o - 1]) ^ 0x58) | (buf[o] & 0x80)
                                st8[row] = 1 if v != 0 else 0
                                if bad == 0:
                                    sc[NSTATE] += 1
                                    tracks[track, 2] += 1
                                    pos = sub
                                    continue
                            elif bad == 0:
                                row = sc[NPT]
                                for k in range(3):
                                    o = start + dst[10 + k]
                                    pts[row, k] = _i64(buf, o) if o >= start else 0
                                    if bydest and o >= start:
                                        bad |= np.int64(buf[o - 1]) ^ (0x09 + 8 * k)
                                if bad == 0:
                                    sc[NPT] += 1
                                    feats[feat, 5] += 1
                                    pos = sub
                                    continue
                        slot = _match(lay, t, buf, start, sub - start)
                        if slot < 0:
                            break
                        if t == 0:
                            child_row = sc[NSTATE]
                            sc[NSTATE] += 1
                            _zero_state(st64, st32, st8, child_row)
                            tracks[track, 2] += 1
                        else:
                            child_row = sc[NPT]
                            sc[NPT] += 1
                            pts[child_row, 0] = pts[child_row, 1] = pts[child_row, 2] = 0
                            feats[feat, 5] += 1
                        _fill(lay, t, slot, buf, start, child_row, st64, st32, st8, pts, sigp)
                        pos = sub
                else:
                    learning, learn_t, learn_start = True, t, start
                    cur[1] = 0
            if child >= 0:
                if depth + 1 >= _MAX_DEPTH:
                    ok = False
                    break
                depth += 1
                kind_at[depth], stop_at[depth], row_at[depth] = child, sub, child_row
                pos = start
        else:  # groups (3, 4) and invalid wire types
            ok = False
    if not ok:
        sc[STATUS] = 1
