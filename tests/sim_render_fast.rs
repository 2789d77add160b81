//! The fast renderer draws the same objects at the same pixels as the reference renderer (the renderer
//! before the speed work), with the same brightness per object class, on frames spread over the demo flight.

mod sim_common;

use linescout::sim::scene::OBJ_TERRAIN;
use linescout::sim::{Renderer, Simulation};

#[test]
fn fast_renderer_matches_the_reference_renderer() {
    let sim = Simulation::load(&sim_common::demo_scene(), 0.1, None).expect("scene loads");
    let times = sim.frame_times(None);
    let (mut same, mut px, mut far_diff) = (0usize, 0usize, 0usize);
    for k in [1, times.len() / 3, 2 * times.len() / 3] {
        let t = times[k];
        let (fl, fr, _) = sim.render_pair_with(t, 5, Renderer::Fast);
        let (rl, rr, _) = sim.render_pair_with(t, 5, Renderer::Reference);
        for (f, r) in [(&fl, &rl), (&fr, &rr)] {
            same += f.ids.iter().zip(&r.ids).filter(|(a, b)| a == b).count();
            px += f.ids.len();
            // Range of the centre sample: the same surfaces at the same distances.
            for (i, (a, b)) in f.range_m.iter().zip(&r.range_m).enumerate() {
                // (Both ground searches step ≥ 1.5 % of the distance and may differ on grazing crests far
                // away; near surfaces must be the same.)
                if f.ids[i] == r.ids[i] && a.is_finite() && (a - b).abs() > 1e-3 * a.max(1.0) {
                    assert!(*a > 200.0, "t = {t} s pixel {i}: range {a} vs {b}");
                    far_diff += 1;
                }
            }
            // Mean colour of the ground and of everything else within a few 8-bit levels.
            for ground in [true, false] {
                let (mut sf, mut sr, mut n) = ([0f64; 3], [0f64; 3], 0usize);
                for i in 0..f.ids.len() {
                    if (f.ids[i] == OBJ_TERRAIN) == ground && f.ids[i] == r.ids[i] {
                        for c in 0..3 {
                            sf[c] += f.bgr[3 * i + c] as f64;
                            sr[c] += r.bgr[3 * i + c] as f64;
                        }
                        n += 1;
                    }
                }
                if n < 500 {
                    continue;
                }
                for c in 0..3 {
                    let (mf, mr) = (sf[c] / n as f64, sr[c] / n as f64);
                    assert!(
                        (mf - mr).abs() < 4.0,
                        "t = {t} s, ground {ground}, channel {c}: mean {mf:.1} vs reference {mr:.1}"
                    );
                }
            }
        }
    }
    let agree = same as f64 / px as f64;
    assert!(
        agree > 0.999,
        "object ids agree on only {agree:.5} of the pixels"
    );
    assert!(
        far_diff * 200 < px,
        "{far_diff} of {px} pixels see the far ground at another range"
    );
}
