// dQ of the attention's input gradient, one invocation per query row: the
// `row` version, for head dims over 32 (up to 256). Appended to
// attention_common.wgsl and attention_backward.wgsl (what it computes, the
// bindings, the entry).
//
// A workgroup's 8 rows all belong to one KV head's group, so the keys each
// lane reads are the same; each walks the keys it sees once, its roped
// query, dO and roped dQ sum in private arrays, and rotates dQ back at the
// end.

// Rows per workgroup, one a lane.
const DQ_ROWS: u32 = 8u;
// The head dim, a pipeline constant in dQ's loops (= p.dh): unrolled, their
// private arrays are registers.
override DQ_DH: u32 = 16u;

// dQ of row `local` of KV head kvh's group rows (query local / g, head
// kvh·g + local % g). The roped query, dO, the key and the roped dQ sum live
// in private arrays indexed by loops over the pipeline constant DQ_DH: they
// unroll and the arrays are registers (dynamically indexed, lavapipe spills
// them at a gather each). Each key's K, V and RoPE rows are loaded once.
fn dq_row(local: u32, kvh: u32) {
    let g = group_size();
    if (local >= p.nq * g) { return; }
    let qi = local / g;
    let h = kvh * g + local % g;
    let ch = DQ_DH / 4u;
    let hc = DQ_DH / 8u;
    let qb = q_index(qi, h);
    let rank = own_rank[qi];
    if (rank == INVALID) {
        for (var c = 0u; c < ch; c++) { dq[qb + c] = vec4<f32>(0.0); }
        return;
    }
    let n_view = view_len[0];
    let qpos = n_view + rank;
    var qr: array<vec4<f32>, 64>;
    var d_o: array<vec4<f32>, 64>;
    var acc: array<vec4<f32>, 64>;
    var kr: array<vec4<f32>, 64>;
    for (var c = 0u; c < hc; c++) {
        let rq = roped_q(qb, qpos, c);
        qr[c] = rq[0];
        qr[hc + c] = rq[1];
    }
    for (var c = 0u; c < ch; c++) {
        d_o[c] = dout[qb + c];
        acc[c] = vec4<f32>(0.0);
    }
    let scale = inverseSqrt(f32(p.dh));
    let lse = fwd_lse[qi * p.nh + h];
    let delta = row_delta(qi, h);
    for (var j = 0u; j < n_view + p.nq; j++) {
        let key = resolve_key(j, kvh, n_view);
        let own = (key.z & 2u) != 0u;
        if ((key.z & 1u) == 0u || !sees(qi, j, n_view, own)) { continue; }
        var s = 0.0;
        for (var c = 0u; c < hc; c++) {
            let rk = roped_k(key.x, own, key.y, c);
            s += dot(qr[c], rk[0]) + dot(qr[hc + c], rk[1]);
            kr[c] = rk[0];
            kr[hc + c] = rk[1];
        }
        var dp = 0.0;
        for (var c = 0u; c < ch; c++) { dp += dot(d_o[c], load_v(key.x, own, c)); }
        let ds = exp(s * scale - lse) * (dp - delta) * scale;
        for (var c = 0u; c < hc; c++) {
            acc[c] += ds * kr[c];
            acc[hc + c] += ds * kr[hc + c];
        }
    }
    for (var c = 0u; c < hc; c++) {
        let cs = rope_cos(qpos, c);
        let sn = rope_sin(qpos, c);
        let lo = acc[c];
        let hi = acc[hc + c];
        dq[qb + c] = lo * cs + hi * sn;
        dq[qb + hc + c] = hi * cs - lo * sn;
    }
}

fn dq_block(b: u32, kvh: u32, lid: u32) { dq_row(b * DQ_ROWS + lid, kvh); }
