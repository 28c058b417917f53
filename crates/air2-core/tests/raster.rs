//! The rasterizer's conventions (docs/method.md §2), checked on pixels, and the bound
//! on what one image may cost.

mod common;

use air2_core::cancel::Cancel;
use air2_core::fixture::{self, FixtureSpec};
use air2_core::proto::air2::v1 as api;
use air2_core::raster::{DEFAULT_MAX_DRAWN_PIXELS, DrawBudget, RasterConfig, RasterError, Rasterizer, View};
use air2_core::scene::{FeatureKind, LaneType, Limits, MapFeature, Scene, Signal};
use common::*;

const GREEN: [u8; 3] = [0, 255, 0];
const YELLOW: [u8; 3] = [255, 255, 0];
const BLACK: [u8; 3] = [0, 0, 0];

fn rasterizer() -> Rasterizer {
    Rasterizer::new(RasterConfig::default()).unwrap()
}

fn scene(s: &api::Scene) -> Scene {
    Scene::from_snapshot(s, &Limits::default(), "scene").unwrap()
}

/// World point at `ahead` metres along `heading` and `left` metres to its left.
fn offset(x: f64, y: f64, heading: f64, ahead: f64, left: f64) -> (f64, f64) {
    (x + ahead * heading.cos() - left * heading.sin(), y + ahead * heading.sin() + left * heading.cos())
}

#[test]
fn the_agent_is_green_at_column_112_row_112_facing_plus_column() {
    let h = 0.7f64;
    let mut s = api::Scene::default();
    s.agents.push(parked(1, api::AgentType::Vehicle, 1000.0, -2000.0, h as f32));
    // A second car 20 m ahead and one 10 m to the left.
    let (ax, ay) = offset(1000.0, -2000.0, h, 20.0, 0.0);
    let (lx, ly) = offset(1000.0, -2000.0, h, 0.0, 10.0);
    s.agents.push(parked(2, api::AgentType::Vehicle, ax, ay, h as f32));
    s.agents.push(parked(3, api::AgentType::Pedestrian, lx, ly, 0.0));
    let img = rasterizer().render(&scene(&s), 0, None).unwrap();
    assert_eq!((img.width(), img.height()), (448, 224));
    assert_eq!(img.rgb(112, 112), GREEN);
    // The box is 4.5 m long (±5.6 px) along +column and 2 m wide (±2.5 px) along rows.
    assert_eq!(img.rgb(112 + 5, 112), GREEN);
    assert_eq!(img.rgb(112 - 5, 112), GREEN);
    assert_eq!(img.rgb(112 + 8, 112), BLACK);
    assert_eq!(img.rgb(112, 112 + 2), GREEN);
    assert_eq!(img.rgb(112, 112 + 4), BLACK);
    // 20 m ahead = +50 columns; 10 m to the left = +25 rows (AIR's mirror).
    assert_eq!(img.rgb(162, 112), YELLOW);
    assert_eq!(img.rgb(112, 137), YELLOW);
    assert_eq!(img.rgb(112, 87), BLACK);
}

#[test]
fn history_frames_fade_by_0_85_and_invalid_states_are_not_drawn() {
    // A 1 m box 30 m ahead moving 4 m (10 px) per frame forward, one frame invalid.
    let mut s = api::Scene::default();
    s.agents.push(parked(1, api::AgentType::Vehicle, 0.0, 0.0, 0.0));
    let mut mover = parked(2, api::AgentType::Vehicle, 0.0, 0.0, 0.0);
    for (t, st) in mover.history.iter_mut().enumerate() {
        *st = api::AgentState { length: 1.0, width: 1.0, ..state(30.0 + 4.0 * t as f64, 0.0, 0.0) };
    }
    mover.history[4].valid = false;
    s.agents.push(mover);
    let img = rasterizer().render(&scene(&s), 0, None).unwrap();
    for t in 0..11 {
        let col = 187 + 10 * t as u32;
        let px = img.rgb(col, 112);
        if t == 4 {
            assert_eq!(px, BLACK, "frame {t} is invalid and must not be drawn");
            continue;
        }
        let want = 255.0 * 0.85f64.powi(10 - t);
        assert!(
            (f64::from(px[0]) - want).abs() <= 1.0 && px[0] == px[1] && px[2] == 0,
            "frame {t}: {px:?}, want {want:.1}"
        );
    }
}

#[test]
fn the_agent_layer_replaces_the_road_per_channel() {
    let mut s = two_cars();
    // A lane straight through the first agent's centre, along its heading.
    let (x, y) = (100.0, 200.0);
    let (a, b) = (offset(x, y, 0.3, -30.0, 0.0), offset(x, y, 0.3, 30.0, 0.0));
    s.map_features = vec![lane(10, &[a, b])];
    s.traffic_signals.clear();
    let img = rasterizer().render(&scene(&s), 0, None).unwrap();
    // Off the agent, the lane has its colour; under the green agent, the
    // green channel is the agent's and red/blue (zero in green) are the road's.
    let lane_px = img.rgb(112 - 20, 112);
    assert!(lane_px[2] > 200 && lane_px[0] > 150, "lane colour {lane_px:?}");
    let under = img.rgb(112, 112);
    assert_eq!(under[1], 255);
    assert!(under[0] > 150 && under[2] > 200, "road shows through the agent's zero channels: {under:?}");
}

#[test]
fn signals_recolour_the_lanes_they_control() {
    let palette = RasterConfig::default().palette;
    let mut s = api::Scene::default();
    s.agents.push(parked(1, api::AgentType::Vehicle, 0.0, 0.0, 0.0));
    // Three lanes 10, 20, 30 m to the left, one each: stop, caution, uncontrolled.
    for (i, id) in [(1, 11), (2, 12), (3, 13)] {
        let y = 10.0 * f64::from(i);
        s.map_features.push(lane(id, &[(-40.0, y), (100.0, y)]));
    }
    s.traffic_signals.push(api::TrafficSignal { lane_id: 11, state: api::SignalState::Stop as i32, stop_point: None });
    s.traffic_signals.push(api::TrafficSignal {
        lane_id: 12,
        state: api::SignalState::ArrowCaution as i32,
        stop_point: None,
    });
    let img = rasterizer().render(&scene(&s), 0, None).unwrap();
    assert_eq!(img.rgb(200, 137), palette.signal_stop);
    assert_eq!(img.rgb(200, 162), palette.signal_caution);
    assert_eq!(img.rgb(200, 187), palette.lane_surface_street);
}

#[test]
fn green_mode_draws_the_partner_green() {
    let s = scene(&two_cars());
    let r = rasterizer();
    let view = r.view(&s, 0).unwrap();
    let p = s.current_state(1);
    let (c, row) = view.to_pixel(p.x, p.y);
    let (c, row) = (c.round() as u32, row.round() as u32);
    assert_eq!(r.render(&s, 0, None).unwrap().rgb(c, row), YELLOW);
    assert_eq!(r.render(&s, 0, Some(1)).unwrap().rgb(c, row), GREEN);
}

#[test]
fn what_is_outside_the_view_changes_nothing() {
    let base = two_cars();
    let mut far = base.clone();
    // Far away map and agents, and a long lane that crosses the view.
    far.map_features.push(lane(500, &[(5000.0, 5000.0), (5100.0, 5000.0)]));
    far.agents.push(parked(9, api::AgentType::Vehicle, -3000.0, 200.0, 0.0));
    let r = rasterizer();
    assert_eq!(r.render(&scene(&base), 0, None).unwrap(), r.render(&scene(&far), 0, None).unwrap());
    let mut crossing = base.clone();
    crossing.map_features.push(lane(501, &[(-5000.0, 200.0), (5000.0, 200.0)]));
    assert_ne!(r.render(&scene(&base), 0, None).unwrap(), r.render(&scene(&crossing), 0, None).unwrap());
}

#[test]
fn the_rerasterized_image_is_the_base_plus_an_orange_path() {
    let s = scene(&two_cars());
    let r = rasterizer();
    let base = r.render(&s, 0, None).unwrap();
    // The partner drives straight ahead of agent 0, 1 m per step.
    let view = r.view(&s, 0).unwrap();
    let traj: Vec<[f64; 2]> = (1..=80)
        .map(|i| {
            let (x, y) = offset(100.0, 200.0, 0.3, 20.0 + f64::from(i), 8.0);
            [x, y]
        })
        .collect();
    let img = r.overlay(&base, &s, 0, &traj).unwrap();
    assert_ne!(img, base);
    // Nearest segment (2 Hz points 0 and 1: steps 4 and 9) at full orange.
    let (c, row) = view.to_pixel((traj[4][0] + traj[9][0]) / 2.0, (traj[4][1] + traj[9][1]) / 2.0);
    assert_eq!(img.rgb(c.round() as u32, row.round() as u32), [255, 155, 55]);
    // The last segment (14) is faded by 0.9^14.
    let (c, row) = view.to_pixel((traj[74][0] + traj[79][0]) / 2.0, (traj[74][1] + traj[79][1]) / 2.0);
    let px = img.rgb(c.round() as u32, row.round() as u32);
    assert!((f64::from(px[0]) - 255.0 * 0.9f64.powi(14)).abs() <= 1.5, "{px:?}");
    // Pixels away from the path are untouched.
    let mut changed = 0;
    for row in 0..224 {
        for col in 0..448 {
            if img.rgb(col, row) != base.rgb(col, row) {
                changed += 1;
                let (x, y) = view.to_world(f64::from(col), f64::from(row));
                let near = traj.iter().any(|p| (p[0] - x).hypot(p[1] - y) < 3.0);
                assert!(near, "pixel ({col},{row}) changed away from the path");
            }
        }
    }
    assert!(changed > 100, "{changed}");
    let err = r.overlay(&base, &s, 0, &traj[..10]).unwrap_err();
    assert!(err.to_string().contains("80"), "{err}");
}

#[test]
fn chw_buffer_is_planar_rgb_in_unit_range() {
    let s = scene(&two_cars());
    let img = rasterizer().render(&s, 0, None).unwrap();
    let chw = img.to_chw();
    let (w, h) = (448usize, 224usize);
    assert_eq!(chw.len(), 3 * w * h);
    for (row, col) in (0..h).flat_map(|r| (0..w).map(move |c| (r, c))) {
        let rgb = img.rgb(col as u32, row as u32);
        for c in 0..3 {
            assert_eq!(chw[c * w * h + row * w + col], air2_core::raster::unit(rgb[c]), "({col}, {row}) channel {c}");
        }
    }
    assert!(chw.iter().all(|v| (0.0..=1.0).contains(v)));
    let mut bytes = vec![0u8; 3 * w * h];
    img.write_chw_u8(&mut bytes);
    assert!(
        bytes.iter().zip(&chw).all(|(&b, &f)| air2_core::raster::unit(b) == f),
        "u8 shards decode to the same tensor"
    );
    // Appending (a batch's images one after another) keeps what is there.
    let mut batch = vec![7.0f32];
    img.append_chw(&mut batch);
    img.append_chw(&mut batch);
    assert_eq!((batch[0], &batch[1..=chw.len()], &batch[1 + chw.len()..]), (7.0, &chw[..], &chw[..]));
}

#[test]
fn view_round_trips_and_config_round_trips_through_json() {
    let cfg = RasterConfig::default();
    let v = View::new(&cfg, 10.0, -5.0, 2.0);
    let (c, r) = v.to_pixel(17.0, 3.0);
    let (x, y) = v.to_world(f64::from(c), f64::from(r));
    assert!((x - 17.0).abs() < 1e-4 && (y - 3.0).abs() < 1e-4);
    let json = serde_json::to_string(&cfg).unwrap();
    assert_eq!(serde_json::from_str::<RasterConfig>(&json).unwrap(), cfg);
    let bad = RasterConfig { pixels_per_metre: 0.0, ..RasterConfig::default() };
    assert!(Rasterizer::new(bad).is_err());
    assert!(serde_json::from_str::<RasterConfig>(r#"{"widht": 3}"#).is_err(), "unknown keys are refused");
}

#[test]
fn an_agent_without_a_current_state_is_an_error_not_a_panic() {
    let mut s = two_cars();
    s.agents[1].history[10].valid = false;
    let s = scene(&s);
    assert!(rasterizer().render(&s, 1, None).is_err());
    assert!(rasterizer().render(&s, 7, None).is_err());
}

/// Against the independent OpenCV drawing of the same conventions in
/// ../shared/womd/reference: not pixel equality (different anti-aliasing),
/// but where things are drawn must agree.
#[test]
fn agrees_with_the_reference_rasters_of_real_1() {
    let Some(dir) = air2_core::fixture::shared_data("womd") else { return };
    let rec = air2_core::tfrecord::RecordReader::open(dir.join("real-1.tfrecord")).unwrap().next().unwrap().unwrap();
    let s = Scene::from_womd_bytes(&rec, &Limits::default(), "scenario").unwrap();
    let agent = s.agent_index(1676).unwrap();
    let ours = rasterizer().render(&s, agent, None).unwrap();
    let reference = tiny_skia::Pixmap::load_png(dir.join("reference/real-1.track1676.base.png")).unwrap();
    let (mut both, mut either) = (0, 0);
    for row in 0..224 {
        for col in 0..448 {
            let p = reference.pixel(col, row).unwrap();
            let theirs = p.red() > 40 || p.green() > 40 || p.blue() > 40;
            let o = ours.rgb(col, row);
            let mine = o.iter().any(|&v| v > 40);
            both += usize::from(theirs && mine);
            either += usize::from(theirs || mine);
        }
    }
    let iou = both as f64 / either as f64;
    eprintln!("drawn-pixel IoU with the reference: {iou:.3}");
    assert!(iou > 0.6, "drawn-pixel IoU with the reference is {iou:.3}");
    assert_eq!(ours.rgb(112, 112)[1], 255, "the agent is green at its pixel");
}

/// Two cars and one lane of `n` points zig-zagging across the whole width of
/// agent 0's view: every segment walks all 448 columns.
fn zigzag(n: usize) -> Scene {
    let mut s = scene(&two_cars());
    let view = rasterizer().view(&s, 0).unwrap();
    let points = (0..n)
        .map(|i| {
            let (x, y) = view.to_world(if i % 2 == 0 { 0.0 } else { 447.0 }, (i * 37 % 224) as f64);
            [x, y]
        })
        .collect();
    s.map_features.push(MapFeature::new(99, FeatureKind::Lane(LaneType::SurfaceStreet), points));
    s
}

#[test]
fn a_million_point_zigzag_is_refused_within_one_segment_of_the_budget() {
    let s = zigzag(1_000_000);
    let r = rasterizer();
    for limit in [10_000, DEFAULT_MAX_DRAWN_PIXELS] {
        let err = r.render_within(&s, 0, None, &DrawBudget::new(limit, None)).unwrap_err();
        let RasterError::TooMuchToDraw { agent_id, pixels, limit: reported } = err else {
            panic!("{err}");
        };
        assert_eq!((agent_id, reported), (1, limit));
        // The segment that passes the limit is refused before it is walked,
        // and a segment walks at most the image's 448 columns.
        assert!(pixels > limit && pixels <= limit + 448, "stopped at {pixels} for a limit of {limit}");
        let message = err.to_string();
        assert!(
            message.contains("agent 1's view") && message.contains(&format!("more than {limit} pixels")),
            "{message}"
        );
    }
    // The same lane, a thousand points long, is drawn.
    assert!(r.render_within(&zigzag(1000), 0, None, &DrawBudget::default()).is_ok());
}

#[test]
fn a_raised_cancel_flag_stops_render_and_overlay() {
    let s = scene(&two_cars());
    let r = rasterizer();
    let cancel = Cancel::new();
    let budget = DrawBudget::new(DEFAULT_MAX_DRAWN_PIXELS, Some(cancel.clone()));
    let base = r.render_within(&s, 0, None, &budget).unwrap();
    let future = s.current_state(1).constant_velocity_future();
    assert!(r.overlay_within(&base, &s, 0, &future, &budget).is_ok());
    cancel.cancel();
    assert_eq!(r.render_within(&s, 0, None, &budget), Err(RasterError::Cancelled));
    assert_eq!(r.render_within(&s, 0, Some(1), &budget), Err(RasterError::Cancelled));
    assert_eq!(r.overlay_within(&base, &s, 0, &future, &budget), Err(RasterError::Cancelled));
}

#[test]
fn a_flag_raised_mid_drawing_stops_it_within_the_feature() {
    // Unbudgeted, this lane plots 4.5e8 pixels: several seconds even
    // optimised. Only a check inside the feature's loop stops it soon.
    let s = zigzag(1_000_000);
    let r = rasterizer();
    let cancel = Cancel::new();
    let budget = DrawBudget::new(u64::MAX, Some(cancel.clone()));
    let raise = std::thread::spawn(move || {
        std::thread::sleep(std::time::Duration::from_millis(100));
        cancel.cancel();
        std::time::Instant::now()
    });
    let got = r.render_within(&s, 0, None, &budget);
    let stopped = std::time::Instant::now();
    let raised = raise.join().unwrap();
    assert_eq!(got, Err(RasterError::Cancelled));
    let late = stopped.saturating_duration_since(raised);
    assert!(late < std::time::Duration::from_secs(1), "stopped {late:?} after the flag went up");
}

#[test]
fn the_default_budget_draws_ordinary_scenes_exactly_as_unbudgeted() {
    let r = rasterizer();
    let budget = DrawBudget::default();
    for spec in [FixtureSpec::womd_sized(3), FixtureSpec::small(1)] {
        let s = Scene::from_womd(&fixture::scenario(&spec), &Limits::default(), "scenario").unwrap();
        let predictable: Vec<usize> = (0..s.agents.len())
            .filter(|&a| s.agents[a].agent_type.is_predicted() && s.current_state(a).valid)
            .collect();
        assert!(predictable.len() >= 2);
        // Every fourth agent keeps this quick unoptimised; each drawn three ways.
        for (k, &a) in predictable.iter().enumerate().step_by(4) {
            let partner = predictable[(k + 1) % predictable.len()];
            let base = r.render(&s, a, None).unwrap();
            assert_eq!(r.render_within(&s, a, None, &budget).unwrap(), base, "agent {a}");
            assert_eq!(
                r.render_within(&s, a, Some(partner), &budget).unwrap(),
                r.render(&s, a, Some(partner)).unwrap()
            );
            let future = s.current_state(partner).constant_velocity_future();
            assert_eq!(
                r.overlay_within(&base, &s, a, &future, &budget).unwrap(),
                r.overlay(&base, &s, a, &future).unwrap()
            );
        }
    }
}

#[test]
fn the_first_signal_listed_for_a_lane_colours_it() {
    use air2_core::scene::SignalState::*;
    let palette = RasterConfig::default().palette;
    let mut s = api::Scene::default();
    s.agents.push(parked(1, api::AgentType::Vehicle, 0.0, 0.0, 0.0));
    // Lanes 10, 20, 30 and 40 m to the left.
    for (i, id) in [(1, 13), (2, 11), (3, 12), (4, 14)] {
        let y = 10.0 * f64::from(i);
        s.map_features.push(lane(id, &[(-40.0, y), (100.0, y)]));
    }
    let mut s = scene(&s);
    // Listed out of id order, with repeats: the first for each lane wins.
    s.signals = [(12, Go), (13, Stop), (12, Stop), (13, Go), (11, Caution), (12, Caution), (13, Caution)]
        .map(|(lane_id, state)| Signal { lane_id, state })
        .to_vec();
    let img = rasterizer().render(&s, 0, None).unwrap();
    assert_eq!(img.rgb(200, 137), palette.signal_stop, "lane 13");
    assert_eq!(img.rgb(200, 162), palette.signal_caution, "lane 11");
    assert_eq!(img.rgb(200, 187), palette.signal_go, "lane 12");
    assert_eq!(img.rgb(200, 212), palette.lane_surface_street, "lane 14 has no signal");
}

/// The exact bytes of fixture rasters (base, green and re-rasterized, two
/// scenes). The shipped models were trained on these pixels: a change to the
/// rasterizer that moves any of them is a train/serve skew until the models
/// are retrained, so it must be deliberate (then update the digests).
#[test]
fn fixture_rasters_are_byte_identical_to_the_ones_the_models_were_trained_on() {
    use air2_core::fixture::{FixtureSpec, scenario};
    use sha2::{Digest, Sha256};
    let r = rasterizer();
    let mut digests = Vec::new();
    for spec in [FixtureSpec::small(1), FixtureSpec::womd_sized(2)] {
        let s = Scene::from_womd(&scenario(&spec), &air2_core::scene::Limits::default(), "s").unwrap();
        let pair = s.interacting_pair().unwrap();
        let base = r.render(&s, pair[0], None).unwrap();
        let green = r.render(&s, pair[0], Some(pair[1])).unwrap();
        let future = s.current_state(pair[1]).constant_velocity_future();
        let overlay = r.overlay(&base, &s, pair[0], &future).unwrap();
        for img in [&base, &green, &overlay] {
            let mut bytes = vec![0u8; 3 * (img.width() * img.height()) as usize];
            img.write_chw_u8(&mut bytes);
            digests.push(format!("{:x}", Sha256::digest(&bytes))[..16].to_string());
        }
    }
    eprintln!("{digests:?}");
    assert_eq!(digests, RASTER_DIGESTS);
}
const RASTER_DIGESTS: [&str; 6] = [
    "e1566cca17e09ac0",
    "dc7555df9b3ba147",
    "40bd612670a4867c",
    "62349e733e0b7fee",
    "30c24fe1863469d8",
    "b4fc47f257d036e1",
];
