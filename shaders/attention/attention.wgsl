// Attention over a read view: the attention entry point. What it computes,
// its bindings and its version are described in attention_common.wgsl, which
// this file is appended to.

@group(0) @binding(8) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

@compute @workgroup_size(64)
fn attention(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wg: vec3<u32>,
) {
    resolve_offsets();
    let kvh = wg.y;
    let row0 = wg.x * BR;
    if (lid == 0u) { n_view_shared = view_len[0]; }
    let n_view = workgroupUniformLoad(&n_view_shared);
    load_rows(lid, row0, kvh, n_view);
    if (lid < BR) {
        row_m[lid] = NEG_INF;
        row_l[lid] = 0.0;
    }
    var acc: array<vec4<f32>, 8>;
    let n_keys = n_view + p.nq;
    let tiles = (n_keys + BK - 1u) / BK;
    for (var t = 0u; t < tiles; t++) {
        let j = t * BK + lid;
        let key = resolve_key(j, kvh, n_view);
        key_base[lid] = select(0u, key.x, (key.z & 1u) != 0u);
        key_own[lid] = (key.z >> 1u) & 1u;
        workgroupBarrier();   // qs, row_q (first tile) and key_* ready
        let s = key_scores(key, j, n_view);
        for (var r = 0u; r < BR; r++) { scores[r * BK + lid] = s[r]; }
        workgroupBarrier();
        if (lid < BR) {
            // Online softmax for row `lid` over this tile.
            var mt = NEG_INF;
            for (var k = 0u; k < BK; k++) { mt = max(mt, scores[lid * BK + k]); }
            let m_old = row_m[lid];
            let m_new = max(m_old, mt);
            var sum = 0.0;
            for (var k = 0u; k < BK; k++) {
                let sv = scores[lid * BK + k];
                let e = select(0.0, exp(sv - m_new), sv > NEG_INF);
                scores[lid * BK + k] = e;
                sum += e;
            }
            let alpha = select(1.0, exp(m_old - m_new), m_old > NEG_INF);
            row_alpha[lid] = alpha;
            row_m[lid] = m_new;
            row_l[lid] = row_l[lid] * alpha + sum;
        }
        workgroupBarrier();
        if (lid < chunks()) {
            for (var r = 0u; r < BR; r++) { acc[r] *= row_alpha[r]; }
            for (var k = 0u; k < BK; k++) {
                var v = vec4<f32>(0.0);
                if (key_own[k] != 0u) {
                    v = kv_own[own_v_off() + key_base[k] + lid];
                } else {
                    v = kv_ring[p.v_off + key_base[k] + lid];
                }
                for (var r = 0u; r < BR; r++) { acc[r] += scores[r * BK + k] * v; }
            }
        }
        workgroupBarrier();   // before the next tile overwrites scores and keys
    }
    let g = group_size();
    for (var r = 0u; r < BR; r++) {
        let qi = row_q[r];
        if (qi == INVALID) {
            // Rows past the end have nowhere to go; invalid queries output zeros.
            let rr = row0 + r;
            if (rr < p.nq * g && lid < chunks()) {
                let h = kvh * g + rr % g;
                out[((rr / g) * p.nh + h) * chunks() + lid] = vec4<f32>(0.0);
            }
            if (rr < p.nq * g && lid == 0u) { lse[(rr / g) * p.nh + kvh * g + rr % g] = NEG_INF; }
            continue;
        }
        let h = kvh * g + (row0 + r) % g;
        let l = row_l[r];
        if (lid < chunks()) {
            out[(qi * p.nh + h) * chunks() + lid] = select(vec4<f32>(0.0), acc[r] / l, l > 0.0);
        }
        if (lid == 0u) { lse[qi * p.nh + h] = row_m[r] + log(l); }
    }
}
