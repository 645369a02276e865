//! How observations become a request: which camera goes under which key and
//! how it is preprocessed, which vectors make up each state array, where the
//! instruction goes. openpi's LIBERO client is the documented example.

use serde::Deserialize;
use vlaps_plugin_api::Observation;

use crate::image::Rgb;
use vlaps_wire::{Array, Dtype, Field};

/// One image entry of the request.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageInput {
    /// The request key, e.g. `"observation/image"`.
    pub key: String,
    /// The world's camera, e.g. `"agentview"`.
    pub camera: String,
    /// `img[::-1, ::-1]` first, as openpi's LIBERO client does.
    #[serde(default)]
    pub rotate_180: bool,
    /// `[height, width]`: openpi's `resize_with_pad` to this size.
    pub resize_with_pad: Option<[usize; 2]>,
}

/// One float array of the request, the concatenation of observation vectors.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateInput {
    /// The request key, e.g. `"observation/state"`.
    pub key: String,
    /// Vector names; `axis_angle(name)` turns a quaternion (x, y, z, w) into
    /// its axis-angle vector, as openpi's LIBERO client does with `robot0_eef_quat`.
    pub vectors: Vec<String>,
    /// `"float32"` or `"float64"`.
    #[serde(default = "default_dtype")]
    pub dtype: String,
}

fn default_dtype() -> String {
    "float32".into()
}

/// What goes into every request.
#[derive(Debug, Clone)]
pub struct Layout {
    pub images: Vec<ImageInput>,
    pub states: Vec<(StateInput, Dtype, Vec<Part>)>,
    /// The request key of the instruction; `None` leaves it out.
    pub prompt: Option<String>,
}

/// One element of [`StateInput::vectors`], parsed.
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    Vector(String),
    AxisAngle(String),
}

impl Part {
    fn parse(text: &str) -> Part {
        match text.strip_prefix("axis_angle(").and_then(|t| t.strip_suffix(')')) {
            Some(name) => Part::AxisAngle(name.trim().to_string()),
            None => Part::Vector(text.to_string()),
        }
    }
}

impl Layout {
    pub fn new(images: Vec<ImageInput>, states: Vec<StateInput>, prompt: Option<String>) -> Result<Layout, String> {
        let mut keys: Vec<&str> =
            images.iter().map(|i| i.key.as_str()).chain(states.iter().map(|s| s.key.as_str())).collect();
        keys.extend(prompt.as_deref());
        for (i, key) in keys.iter().enumerate() {
            if keys[..i].contains(key) {
                return Err(format!("the request key \"{key}\" is used twice"));
            }
        }
        let states = states
            .into_iter()
            .map(|s| {
                let dtype = Dtype::parse_float(&s.dtype).ok_or_else(|| {
                    format!("state \"{}\": dtype \"{}\" (expected \"float32\" or \"float64\")", s.key, s.dtype)
                })?;
                let parts = s.vectors.iter().map(|v| Part::parse(v)).collect();
                Ok((s, dtype, parts))
            })
            .collect::<Result<_, String>>()?;
        Ok(Layout { images, states, prompt })
    }

    /// The cameras the layout reads, each once.
    pub fn cameras(&self) -> Vec<String> {
        let mut cameras: Vec<String> = Vec::new();
        for image in &self.images {
            if !cameras.contains(&image.camera) {
                cameras.push(image.camera.clone());
            }
        }
        cameras
    }

    /// The request for `observations`: one observation with openpi's shapes,
    /// or, with `batched`, arrays with a leading batch dimension and a list of prompts.
    pub fn request(
        &self,
        observations: &[&Observation],
        instruction: &str,
        batched: bool,
    ) -> Result<Vec<(String, Field)>, String> {
        assert!(batched || observations.len() == 1, "an unbatched request carries one observation");
        let lead = |shape: Vec<usize>| if batched { [vec![observations.len()], shape].concat() } else { shape };
        let mut fields = Vec::new();
        for input in &self.images {
            let mut data = Vec::new();
            let mut shape = Vec::new();
            for observation in observations {
                let image = self.image(observation, input)?;
                shape = vec![image.height, image.width, 3];
                data.extend_from_slice(&image.pixels);
            }
            fields.push((input.key.clone(), Field::Array(Array::u8(lead(shape), data))));
        }
        for (input, dtype, parts) in &self.states {
            let mut values = Vec::new();
            for observation in observations {
                for part in parts {
                    part.append(observation, &mut values)?;
                }
            }
            let per_observation = values.len() / observations.len().max(1);
            fields.push((input.key.clone(), Field::Array(Array::floats(*dtype, lead(vec![per_observation]), &values))));
        }
        if let Some(key) = &self.prompt {
            let field = match batched {
                true => Field::Texts(vec![instruction.to_string(); observations.len()]),
                false => Field::Text(instruction.to_string()),
            };
            fields.push((key.clone(), field));
        }
        Ok(fields)
    }

    fn image(&self, observation: &Observation, input: &ImageInput) -> Result<Rgb, String> {
        let image = observation.image(&input.camera).ok_or_else(|| {
            format!("the observation has no image of camera \"{}\" (for \"{}\")", input.camera, input.key)
        })?;
        let mut rgb = Rgb { height: image.height as usize, width: image.width as usize, pixels: image.pixels.clone() };
        if !image.is_whole() {
            return Err(format!(
                "camera \"{}\": {} bytes for {}x{} RGB",
                input.camera,
                rgb.pixels.len(),
                rgb.height,
                rgb.width
            ));
        }
        if input.rotate_180 {
            rgb = rgb.rotate_180();
        }
        if let Some([height, width]) = input.resize_with_pad {
            rgb = rgb.resize_with_pad(height, width);
        }
        Ok(rgb)
    }
}

impl Part {
    fn append(&self, observation: &Observation, out: &mut Vec<f64>) -> Result<(), String> {
        let name = match self {
            Part::Vector(name) | Part::AxisAngle(name) => name,
        };
        let values = observation.vector(name).ok_or_else(|| {
            let offered: Vec<&str> = observation.vectors.iter().map(|v| v.name.as_str()).collect();
            format!("the observation has no vector \"{name}\" (it has: {})", offered.join(", "))
        })?;
        match self {
            Part::Vector(_) => out.extend(values.iter().map(|&v| v as f64)),
            Part::AxisAngle(_) => {
                let [x, y, z, w]: [f32; 4] = values.try_into().map_err(|_| {
                    format!("axis_angle({name}): expected a quaternion (x, y, z, w), found {} values", values.len())
                })?;
                out.extend(axis_angle([x as f64, y as f64, z as f64, w as f64]));
            }
        }
        Ok(())
    }
}

/// robosuite's `quat2axisangle` (which openpi's LIBERO client copies): the
/// quaternion (x, y, z, w) as axis times angle, w clipped to [-1, 1].
pub fn axis_angle([x, y, z, w]: [f64; 4]) -> [f64; 3] {
    let w = w.clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    // `math.isclose(den, 0.0)` with its default tolerances: exactly zero.
    if den == 0.0 {
        return [0.0; 3];
    }
    let angle = w.acos();
    [x * 2.0 * angle / den, y * 2.0 * angle / den, z * 2.0 * angle / den]
}

#[cfg(test)]
mod tests {
    use vlaps_plugin_api::{Image, NamedVector};

    use super::*;

    fn observation() -> Observation {
        Observation {
            images: vec![Image { name: "agentview".into(), height: 2, width: 2, pixels: (0..12).collect() }],
            vectors: vec![
                NamedVector { name: "robot0_eef_pos".into(), values: vec![0.1, 0.2, 0.3] },
                // 90 degrees about z.
                NamedVector {
                    name: "robot0_eef_quat".into(),
                    values: vec![0.0, 0.0, std::f32::consts::FRAC_1_SQRT_2, std::f32::consts::FRAC_1_SQRT_2],
                },
            ],
        }
    }

    fn layout(batched_prompt: Option<&str>) -> Layout {
        let images = vec![ImageInput {
            key: "observation/image".into(),
            camera: "agentview".into(),
            rotate_180: true,
            resize_with_pad: None,
        }];
        let states = vec![StateInput {
            key: "observation/state".into(),
            vectors: vec!["robot0_eef_pos".into(), "axis_angle(robot0_eef_quat)".into()],
            dtype: "float64".into(),
        }];
        Layout::new(images, states, batched_prompt.map(String::from)).unwrap()
    }

    #[test]
    fn a_request_has_openpis_keys_shapes_and_dtypes() {
        let o = observation();
        let fields = layout(Some("prompt")).request(&[&o], "go", false).unwrap();
        let Field::Array(image) = &fields[0].1 else { panic!() };
        assert_eq!((image.dtype, &image.shape), (Dtype::U8, &vec![2, 2, 3]));
        assert_eq!(&image.data[..3], &[9, 10, 11], "rotated: the last pixel first");
        let Field::Array(state) = &fields[1].1 else { panic!() };
        assert_eq!((state.dtype, &state.shape), (Dtype::F64, &vec![6]));
        let z = f64::from_le_bytes(state.data[40..48].try_into().unwrap());
        assert!((z - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{z}");
        assert_eq!(fields[2], ("prompt".to_string(), Field::Text("go".into())));
    }

    #[test]
    fn a_batched_request_leads_with_the_batch() {
        let o = observation();
        let fields = layout(Some("prompt")).request(&[&o, &o, &o], "go", true).unwrap();
        let Field::Array(image) = &fields[0].1 else { panic!() };
        assert_eq!(image.shape, vec![3, 2, 2, 3]);
        let Field::Array(state) = &fields[1].1 else { panic!() };
        assert_eq!(state.shape, vec![3, 6]);
        assert_eq!(fields[2].1, Field::Texts(vec!["go".into(); 3]));
    }

    #[test]
    fn missing_inputs_and_duplicate_keys_are_named() {
        let mut o = observation();
        o.vectors.remove(1);
        let e = layout(None).request(&[&o], "go", false).unwrap_err();
        assert!(e.contains("no vector \"robot0_eef_quat\"") && e.contains("robot0_eef_pos"), "{e}");
        let e = Layout::new(Vec::new(), Vec::new(), Some("x".into())).map(|_| ()).and_then(|_| {
            Layout::new(
                vec![ImageInput { key: "x".into(), camera: "c".into(), rotate_180: false, resize_with_pad: None }],
                Vec::new(),
                Some("x".into()),
            )
            .map(|_| ())
        });
        assert!(e.unwrap_err().contains("\"x\" is used twice"));
    }

    #[test]
    fn axis_angle_matches_robosuite() {
        assert_eq!(axis_angle([0.0, 0.0, 0.0, 1.0]), [0.0; 3]);
        let [x, y, z] = axis_angle([1.0, 0.0, 0.0, 0.0]);
        assert!((x - std::f64::consts::PI).abs() < 1e-12 && y == 0.0 && z == 0.0);
    }
}
