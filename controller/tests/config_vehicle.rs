//! The `[vehicle]` table reaches the core: the preset and its overrides become the
//! `CarParams`, and with the bicycle and `bound_lateral_acceleration = true` the plan's
//! `uy` box defaults to `+-lat_accel_max`.

use controller::Params;
use controller::config::Config;
use controller::vehicle::CarParams;

fn cfg(text: &str) -> Config {
    Config::from_toml_str(text, "test.toml").expect("valid config")
}

#[test]
fn presets_and_overrides_become_the_car() {
    assert_eq!(CarParams::from_config(&cfg("")), CarParams::full_scale());
    let c = cfg("[vehicle]\npreset = \"scale_1_25\"\n");
    assert_eq!(CarParams::from_config(&c), CarParams::scale_1_25());
    let c = cfg("[vehicle]\nwheelbase = 3.0\nsteer_rate_max = 0.4\naccel_min = -4.0\n");
    let p = CarParams::from_config(&c);
    assert_eq!(
        (p.wheelbase, p.steer_rate_max, p.accel_min),
        (3.0, 0.4, -4.0)
    );
    assert_eq!(p.steer_max, CarParams::full_scale().steer_max);
}

#[test]
fn the_bicycle_bounds_the_plans_lateral_acceleration() {
    // The point mass (default): no uy box, the contract's defaults.
    let d = Params::from_config(&cfg(""));
    assert_eq!((d.uy_min, d.uy_max), (f64::NEG_INFINITY, f64::INFINITY));
    // The bicycle: no box by default, the car's lateral limit when turned on.
    let b = Params::from_config(&cfg("[vehicle]\nmodel = \"bicycle\"\n"));
    assert_eq!((b.uy_min, b.uy_max), (f64::NEG_INFINITY, f64::INFINITY));
    let b = Params::from_config(&cfg(
        "[vehicle]\nmodel = \"bicycle\"\nbound_lateral_acceleration = true\n",
    ));
    assert_eq!((b.uy_min, b.uy_max), (-4.0, 4.0));
    let s = Params::from_config(&cfg(
        "[vehicle]\nmodel = \"bicycle\"\npreset = \"scale_1_25\"\nlat_accel_max = 0.1\n\
         bound_lateral_acceleration = true\n",
    ));
    assert_eq!((s.uy_min, s.uy_max), (-0.1, 0.1));
    // The point mass has no lateral limit of its own to apply.
    let pm = Params::from_config(&cfg("[vehicle]\nbound_lateral_acceleration = true\n"));
    assert_eq!((pm.uy_min, pm.uy_max), (f64::NEG_INFINITY, f64::INFINITY));
    // A configured box wins, key by key.
    let e = Params::from_config(&cfg(
        "[ego]\nuy_max = 2.5\n[vehicle]\nmodel = \"bicycle\"\nbound_lateral_acceleration = true\n",
    ));
    assert_eq!((e.uy_min, e.uy_max), (-4.0, 2.5));
}
