//! Per-scene look: sky gradient, fog, surface colours, marking colours and sun direction, drawn
//! from the scene's weather and its own random stream so that every scene looks a bit different.

use super::caption::Weather;
use super::geom::rng_for;
use rand::Rng;

/// Linear RGB triple in [0, 1].
pub type Rgb = [f32; 3];

/// Everything colour-related for one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Style {
    /// Sky colour at the zenith side of the image.
    pub sky_top: Rgb,
    /// Sky colour at the horizon.
    pub sky_horizon: Rgb,
    /// Colour distant ground fades into.
    pub fog: Rgb,
    /// Fog distance scale (m): visibility ≈ exp(−distance / fog_distance).
    pub fog_distance: f32,
    /// Asphalt.
    pub asphalt: Rgb,
    /// Sidewalk.
    pub sidewalk: Rgb,
    /// Verge (grass / dirt).
    pub verge: Rgb,
    /// Second verge colour (low-frequency patches).
    pub verge2: Rgb,
    /// White markings.
    pub white: Rgb,
    /// Yellow centre markings.
    pub yellow: Rgb,
    /// Unit vector towards the sun (global x, y, z).
    pub sun: [f64; 3],
    /// Ambient light on box faces.
    pub ambient: f32,
    /// Directional (sun) light on box faces.
    pub diffuse: f32,
    /// Overall exposure multiplier.
    pub exposure: f32,
    /// Salt of the ground-texture noise.
    pub salt: u64,
}

fn rgb(r: u8, g: u8, b: u8) -> Rgb {
    [r as f32 / 255.0, g as f32 / 255.0, b as f32 / 255.0]
}

fn jitter<R: Rng>(rng: &mut R, c: Rgb, amount: f32) -> Rgb {
    let k: f32 = rng.gen_range(1.0 - amount..1.0 + amount);
    c.map(|v| (v * k * rng.gen_range(1.0 - amount / 2.0..1.0 + amount / 2.0)).clamp(0.0, 1.0))
}

impl Style {
    /// The style of scene `index` of dataset `seed` under `weather`.
    pub fn for_scene(seed: u64, index: usize, weather: Weather) -> Self {
        let mut rng = rng_for(seed, index, "style");
        let az: f64 = rng.gen_range(0.0..std::f64::consts::TAU);
        let (sky_top, sky_horizon, fog, elev, ambient, diffuse, exposure, fog_d): (Rgb, Rgb, Rgb, f64, f32, f32, f32, f32) = match weather {
            Weather::Clear => (rgb(60, 115, 200), rgb(175, 205, 235), rgb(190, 210, 230), rng.gen_range(0.5..1.1), 0.45, 0.65, 1.0, rng.gen_range(500.0..900.0)),
            Weather::Overcast => (rgb(140, 145, 155), rgb(195, 198, 202), rgb(190, 192, 196), rng.gen_range(0.8..1.4), 0.7, 0.3, 0.9, rng.gen_range(250.0..500.0)),
            Weather::Dusk => (rgb(60, 60, 110), rgb(235, 150, 95), rgb(200, 140, 110), rng.gen_range(0.05..0.25), 0.35, 0.55, 0.75, rng.gen_range(300.0..600.0)),
        };
        let sun = [elev.cos() * az.cos(), elev.cos() * az.sin(), elev.sin()];
        let verge_choices = [rgb(80, 120, 55), rgb(110, 130, 60), rgb(135, 115, 80), rgb(95, 105, 70)];
        let verge = verge_choices[rng.gen_range(0..verge_choices.len())];
        Style {
            sky_top: jitter(&mut rng, sky_top, 0.1),
            sky_horizon: jitter(&mut rng, sky_horizon, 0.06),
            fog: jitter(&mut rng, fog, 0.05),
            fog_distance: fog_d,
            asphalt: jitter(&mut rng, rgb(78, 80, 84), 0.15),
            sidewalk: jitter(&mut rng, rgb(150, 148, 142), 0.1),
            verge: jitter(&mut rng, verge, 0.12),
            verge2: jitter(&mut rng, verge, 0.25),
            white: rgb(225, 225, 220),
            yellow: rgb(220, 180, 40),
            sun,
            ambient,
            diffuse,
            exposure,
            salt: rng.gen(),
        }
    }
}
