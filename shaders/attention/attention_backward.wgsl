// The input gradient of the attention (attention_common.wgsl, which this file
// is appended to) with the view's keys and values fixed: real-time chunking's
// vector–Jacobian product through the action expert (SPEC §10). Only the own
// tokens' queries, keys and values depend on the actions; the view entries
// are the prefix's, constant.
//
// With the forward's s(q,k) = rope(q)·rope(k)/sqrt(dh), p = exp(s − lse)
// (lse, out: the forward's, saved), dO the output's gradient and
// D(q,h) = dO·out:
//   ds(q,k) = p · (dO·v_k − D) / sqrt(dh)
//   dq      = rope⁻¹( Σ_k ds · rope(k) )               over the keys q sees
//   dk_j    = rope⁻¹( Σ_{q,h} ds · rope(q) ),  dv_j = Σ_{q,h} p · dO
//             over the queries that see own token j and the heads of its group
// rope⁻¹ is the rotation by the negated angle (the forward rotation's
// transpose). Invalid queries and invalid own tokens get zeros.
//
// Bindings 1–7 and 10 as attention_common.wgsl; 8 out [nq, nh, dh] and
// 9 lse [nq, nh] (the forward's, read); 11 dout [nq, nh, dh];
// 12 dq [nq, nh, dh] (written, pre-RoPE); 13 dk [nq, nkv, dh] (written,
// pre-RoPE); 14 dv [nq, nkv, dh] (written).
//
// One entry, attention_backward, one dispatch of 8-invocation workgroups:
// the first ones compute dQ, in blocks of one KV head's group rows (so the
// keys a workgroup's lanes read are the same), a version's file after this
// one defining the blocks: attention_backward_lane.wgsl (8 rows a lane, head
// dims up to 32) or attention_backward_row.wgsl (a row a lane, any head
// dim). The workgroups after them compute dK and dV, one invocation per own
// token and KV head, walking the queries. No workgroup memory, no barriers,
// no subgroups, no f16: every adapter. (A tiled version as attention.wgsl's
// portable one, with workgroup memory and barriers, ran 10–30× slower on
// lavapipe.)

@group(0) @binding(8) var<storage, read> fwd_out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> fwd_lse: array<f32>;
@group(0) @binding(11) var<storage, read> dout: array<vec4<f32>>;
@group(0) @binding(12) var<storage, read_write> dq: array<vec4<f32>>;
@group(0) @binding(13) var<storage, read_write> dk: array<vec4<f32>>;
@group(0) @binding(14) var<storage, read_write> dv: array<vec4<f32>>;


fn load_v(base: u32, own: bool, c: u32) -> vec4<f32> {
    if (own) { return kv_own[own_v_off() + base + c]; }
    return kv_ring[p.v_off + base + c];
}

fn q_index(qi: u32, h: u32) -> u32 { return (qi * p.nh + h) * chunks(); }

// D(q, h) = dO · out.
fn row_delta(qi: u32, h: u32) -> f32 {
    let b = q_index(qi, h);
    var d = 0.0;
    for (var c = 0u; c < chunks(); c++) { d += dot(dout[b + c], fwd_out[b + c]); }
    return d;
}

// Whether query qi sees key j (resolved: flags bit 1 own).
fn sees(qi: u32, j: u32, n_view: u32, own: bool) -> bool {
    return !(own && p.state_first != 0u && qi == 0u && (j - n_view) != 0u);
}

// The roped chunk c (and hc + c) of a query row or key: (lo, hi).
fn roped_q(qb: u32, pos: u32, c: u32) -> array<vec4<f32>, 2> {
    let hc = half_chunks();
    let a = q[qb + c];
    let b = q[qb + hc + c];
    let cs = rope_cos(pos, c);
    let sn = rope_sin(pos, c);
    return array<vec4<f32>, 2>(a * cs - b * sn, b * cs + a * sn);
}

fn roped_k(base: u32, own: bool, pos: u32, c: u32) -> array<vec4<f32>, 2> {
    let hc = half_chunks();
    let a = load_k(base, own, c);
    let b = load_k(base, own, hc + c);
    let cs = rope_cos(pos, c);
    let sn = rope_sin(pos, c);
    return array<vec4<f32>, 2>(a * cs - b * sn, b * cs + a * sn);
}

// The dQ blocks first — DQ_ROWS of one KV head's group rows each, per KV
// head — then the dK/dV items, 8 a workgroup. The version's file defines
// DQ_ROWS and dq_block.
@compute @workgroup_size(8)
fn attention_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    resolve_offsets();
    let wg = wid.y * nwg.x + wid.x;
    let per_head = (p.nq * group_size() + DQ_ROWS - 1u) / DQ_ROWS;
    let dq_groups = per_head * p.nkv;
    if (wg < dq_groups) {
        dq_block(wg % per_head, wg / per_head, lid);
    } else {
        dkv_item((wg - dq_groups) * 8u + lid);
    }
}

// dK and dV of own token idx / nkv, KV head idx % nkv.
fn dkv_item(idx: u32) {
    if (idx >= p.nq * p.nkv) { return; }
    let jo = idx / p.nkv;
    let kvh = idx % p.nkv;
    let hc = half_chunks();
    let kb = (jo * p.nkv + kvh) * chunks();
    for (var c = 0u; c < chunks(); c++) {
        dk[kb + c] = vec4<f32>(0.0);
        dv[kb + c] = vec4<f32>(0.0);
    }
    let rank = own_rank[jo];
    if (rank == INVALID) { return; }
    let n_view = view_len[0];
    let kpos = n_view + rank;
    let scale = inverseSqrt(f32(p.dh));
    let gs = group_size();
    for (var qi = 0u; qi < p.nq; qi++) {
        let qrank = own_rank[qi];
        if (qrank == INVALID || !sees(qi, n_view + jo, n_view, true)) { continue; }
        let qpos = n_view + qrank;
        for (var h = kvh * gs; h < (kvh + 1u) * gs; h++) {
            let qb = q_index(qi, h);
            var s = 0.0;
            var dp = 0.0;
            for (var c = 0u; c < hc; c++) {
                let rq = roped_q(qb, qpos, c);
                let rk = roped_k(kb, true, kpos, c);
                s += dot(rq[0], rk[0]) + dot(rq[1], rk[1]);
                dp += dot(dout[qb + c], load_v(kb, true, c))
                    + dot(dout[qb + hc + c], load_v(kb, true, hc + c));
            }
            let pr = exp(s * scale - fwd_lse[qi * p.nh + h]);
            let ds = pr * (dp - row_delta(qi, h)) * scale;
            for (var c = 0u; c < hc; c++) {
                let rq = roped_q(qb, qpos, c);
                dk[kb + c] += ds * rq[0];
                dk[kb + hc + c] += ds * rq[1];
                dv[kb + c] += pr * dout[qb + c];
                dv[kb + hc + c] += pr * dout[qb + hc + c];
            }
        }
    }
    for (var c = 0u; c < hc; c++) {
        let cs = rope_cos(kpos, c);
        let sn = rope_sin(kpos, c);
        let lo = dk[kb + c];
        let hi = dk[kb + hc + c];
        dk[kb + c] = lo * cs + hi * sn;
        dk[kb + hc + c] = hi * cs - lo * sn;
    }
}
