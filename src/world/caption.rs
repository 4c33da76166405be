//! Caption sentences: the road and light, the most notable thing other road users do, and the
//! ego's next move over the following 3 s, e.g. "A two-lane road curving left under an overcast
//! sky; a truck ahead brakes hard; the ego vehicle slows down and keeps straight."

use super::agents::ObjectClass;
use super::config::SynthConfig;
use super::map::Turn;
use super::sim::{Event, Simulation};
use serde::{Deserialize, Serialize};

/// Light and weather of a scene (drives the render style and the caption).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weather {
    /// Blue sky, sun.
    Clear,
    /// Grey sky, soft light.
    Overcast,
    /// Low sun, warm colours.
    Dusk,
}

impl Weather {
    /// Caption phrase.
    pub fn phrase(self) -> &'static str {
        match self {
            Weather::Clear => "under a clear sky",
            Weather::Overcast => "under an overcast sky",
            Weather::Dusk => "at dusk",
        }
    }
}

/// Seconds of future the caption describes.
const HORIZON_S: f64 = 3.0;

/// The caption of frame `f`.
pub fn caption(cfg: &SynthConfig, sim: &Simulation, f: usize) -> String {
    let map = &sim.map;
    let e = &sim.ego[f];
    let t = f as f64 / cfg.fps as f64;
    let lanes = match map.layout.n_lanes {
        2 => "two",
        3 => "three",
        _ => "multi",
    };
    let traffic = if map.layout.n_oncoming > 0 { " with oncoming traffic" } else { "" };
    let geometry = if map.junction_at(e.s).is_some() {
        "crossing an intersection".to_string()
    } else if map.next_junction(e.s).is_some_and(|j| j.s_in - e.s < 45.0) {
        "approaching an intersection".to_string()
    } else {
        let mut k_max: f64 = 0.0;
        let mut a = 0.0;
        while a <= 40.0 {
            let k = map.curvature_at(e.s + a);
            if k.abs() > k_max.abs() {
                k_max = k;
            }
            a += 2.0;
        }
        if k_max > 1.0 / 250.0 {
            "curving left".into()
        } else if k_max < -1.0 / 250.0 {
            "curving right".into()
        } else {
            "running straight".into()
        }
    };
    let first = format!("A {lanes}-lane road{traffic} {geometry} {}", sim.weather.phrase());
    format!("{first}; {}; the ego vehicle {}.", others(sim, f, t), ego_move(cfg, sim, f))
}

/// What other road users do around frame `f`.
fn others(sim: &Simulation, f: usize, t: f64) -> String {
    let e = &sim.ego[f];
    let objs = &sim.objects[f];
    let noun = |id: usize| objs.iter().find(|o| o.id == id).map(|o| o.class.noun()).unwrap_or("vehicle");
    for ev in &sim.events {
        match *ev {
            Event::HardBrake { t: tb, id } if tb >= t - 1.0 && tb <= t + 2.0 => {
                return format!("a {} ahead brakes hard", noun(id));
            }
            Event::CutIn { t: tc, id } if tc >= t - 1.0 && tc <= t + 2.0 => {
                let side = objs
                    .iter()
                    .find(|o| o.id == id)
                    .and_then(|o| o.sd)
                    .map(|(_, d)| if d > e.d { "left" } else { "right" })
                    .unwrap_or("side");
                return format!("a {} cuts in from the {side}", noun(id));
            }
            _ => {}
        }
    }
    let peds: Vec<_> = objs
        .iter()
        .filter(|o| o.class == ObjectClass::Pedestrian)
        .filter(|o| o.sd.is_some_and(|(s, _)| s - e.s > 0.0 && s - e.s < 40.0))
        .collect();
    if peds.iter().any(|p| p.velocity[0].hypot(p.velocity[1]) > 0.1) {
        return "a pedestrian crosses the road ahead".into();
    }
    if !peds.is_empty() {
        return format!("{} waiting at a crossing ahead", if peds.len() == 1 { "a pedestrian is" } else { "pedestrians are" });
    }
    let lead = objs
        .iter()
        .filter(|o| o.class.is_vehicle() && o.dynamic && o.lane == Some(e.lane))
        .filter_map(|o| o.sd.map(|(s, _)| (s - e.s, o)))
        .filter(|(g, _)| *g > 0.0 && *g < 35.0)
        .min_by(|a, b| a.0.total_cmp(&b.0));
    match lead {
        Some((_, o)) => format!("a {} drives ahead in the same lane", o.class.noun()),
        None => "the lane ahead is clear".into(),
    }
}

/// The ego's next move over [`HORIZON_S`].
fn ego_move(cfg: &SynthConfig, sim: &Simulation, f: usize) -> String {
    let map = &sim.map;
    let e = &sim.ego[f];
    let last = (f + (HORIZON_S * cfg.fps as f64) as usize).min(sim.ego.len() - 1);
    let later = &sim.ego[last];
    let dv = later.speed - e.speed;
    let speed = if later.speed < 0.5 && e.speed > 0.5 {
        "stops"
    } else if later.speed < 0.5 {
        "waits"
    } else if dv > 1.5 {
        "speeds up"
    } else if dv < -1.5 {
        "slows down"
    } else {
        "keeps its speed"
    };
    let turn = map.junctions.iter().find(|j| j.s_in < later.s && j.s_out > e.s).map(|j| j.turn);
    let lateral = match turn {
        Some(Turn::Left) => "turns left at the intersection".to_string(),
        Some(Turn::Right) => "turns right at the intersection".to_string(),
        Some(Turn::Straight) => "goes straight through the intersection".to_string(),
        None if later.lane < e.lane => "changes to the left lane".to_string(),
        None if later.lane > e.lane => "changes to the right lane".to_string(),
        None => {
            let dyaw = super::geom::wrap_angle(later.pose.yaw - e.pose.yaw);
            if dyaw > 0.25 {
                "follows the road to the left".into()
            } else if dyaw < -0.25 {
                "follows the road to the right".into()
            } else {
                "keeps straight".into()
            }
        }
    };
    format!("{speed} and {lateral}")
}
