//! `StereoRig`: the calibrated camera pair and its two-view geometry.

use super::distortion::{distort_normalized, undistort_normalized};
use super::{Result, StereoError};
use crate::cvx;
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Point2, Point3, Vector3, Vector4};
use opencv::calib3d;
use opencv::core::{Mat, Rect, Scalar, Size, BORDER_CONSTANT, CV_16SC2};
use opencv::imgproc;
use opencv::prelude::*;

/// One camera's pinhole intrinsics and OpenCV distortion coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6]]).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraIntrinsics {
    pub k: Matrix3<f64>,
    pub dist: Vec<f64>,
}

impl CameraIntrinsics {
    /// A distortion-free camera.
    pub fn ideal(f_px: f64, cx: f64, cy: f64) -> Self {
        Self {
            k: Matrix3::new(f_px, 0.0, cx, 0.0, f_px, cy, 0.0, 0.0, 1.0),
            dist: Vec::new(),
        }
    }

    pub fn fx(&self) -> f64 {
        self.k[(0, 0)]
    }
    pub fn fy(&self) -> f64 {
        self.k[(1, 1)]
    }
    pub fn cx(&self) -> f64 {
        self.k[(0, 2)]
    }
    pub fn cy(&self) -> f64 {
        self.k[(1, 2)]
    }

    /// Raw (distorted) pixel of a point in this camera's frame; `None` behind the camera.
    pub fn project(&self, point_in_cam: &Point3<f64>) -> Option<Point2<f64>> {
        if point_in_cam.z <= 1e-12 {
            return None;
        }
        let (xd, yd) = distort_normalized(
            point_in_cam.x / point_in_cam.z,
            point_in_cam.y / point_in_cam.z,
            &self.dist,
        );
        Some(Point2::new(
            self.fx() * xd + self.k[(0, 1)] * yd + self.cx(),
            self.fy() * yd + self.cy(),
        ))
    }

    /// Undistorted normalised coordinates (X/Z, Y/Z) of a raw pixel.
    pub fn normalize(&self, px: &Point2<f64>) -> (f64, f64) {
        let yd = (px.y - self.cy()) / self.fy();
        let xd = (px.x - self.cx() - self.k[(0, 1)] * yd) / self.fx();
        undistort_normalized(xd, yd, &self.dist)
    }

    fn validate(&self, which: &str) -> Result<()> {
        let ok = self.k.iter().all(|v| v.is_finite())
            && self.fx() > 0.0
            && self.fy() > 0.0
            && (self.k[(2, 2)] - 1.0).abs() < 1e-9
            && self.k[(1, 0)] == 0.0
            && self.k[(2, 0)] == 0.0
            && self.k[(2, 1)] == 0.0;
        if !ok {
            return Err(StereoError::InvalidRig(format!(
                "{which} camera matrix is not a pinhole matrix [fx s cx; 0 fy cy; 0 0 1] with fx, fy > 0"
            )));
        }
        if !matches!(self.dist.len(), 0 | 4 | 5 | 8) || self.dist.iter().any(|v| !v.is_finite()) {
            return Err(StereoError::InvalidRig(format!(
                "{which} distortion has {} coefficients; supported: 0, 4, 5 or 8 (k1 k2 p1 p2 [k3 [k4 k5 k6]])",
                self.dist.len()
            )));
        }
        Ok(())
    }
}

/// The rectifying transforms from `cv::stereoRectify`: `R1 = rect_from_left_cam`, `R2 = rect_right_from_right_cam`,
/// `P1`/`P2` the rectified projections, `Q` the disparity-to-depth matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Rectification {
    pub r1: Matrix3<f64>,
    pub r2: Matrix3<f64>,
    pub p1: Matrix3x4<f64>,
    pub p2: Matrix3x4<f64>,
    pub q: Matrix4<f64>,
}

/// A calibrated stereo pair. Lengths in metres.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoRig {
    pub image_width: u32,
    pub image_height: u32,
    pub left: CameraIntrinsics,
    pub right: CameraIntrinsics,
    /// Rotation of `right_cam_from_left_cam` (OpenCV's R).
    pub r: Matrix3<f64>,
    /// Translation of `right_cam_from_left_cam` in metres (OpenCV's T): for a left-right rig ≈ (-baseline, 0, 0).
    pub t_m: Vector3<f64>,
    pub rect: Rectification,
    /// Physical pixel pitch, when known, for focal lengths in metres.
    pub pixel_pitch_m: Option<f64>,
}

/// A triangulated match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    pub point_in_left_cam: Point3<f64>,
    pub point_in_rect: Point3<f64>,
    pub reproj_err_left_px: f64,
    pub reproj_err_right_px: f64,
    /// Both cameras see the point in front of them.
    pub in_front: bool,
}

impl StereoRig {
    /// Build a rig from intrinsics and extrinsics, computing the rectification with `cv::stereoRectify`
    /// (`CALIB_ZERO_DISPARITY`; `alpha` = 0 keeps only valid pixels, 1 keeps all source pixels).
    pub fn new(
        image_width: u32,
        image_height: u32,
        left: CameraIntrinsics,
        right: CameraIntrinsics,
        r: Matrix3<f64>,
        t_m: Vector3<f64>,
        alpha: f64,
    ) -> Result<Self> {
        let rect =
            compute_rectification(image_width, image_height, &left, &right, &r, &t_m, alpha)?;
        let rig = Self {
            image_width,
            image_height,
            left,
            right,
            r,
            t_m,
            rect,
            pixel_pitch_m: None,
        };
        rig.validate()?;
        Ok(rig)
    }

    /// An already-rectified, distortion-free rig (Middlebury, KITTI rectified, the simulator): both cameras
    /// share `f_px` and `cy`; the right principal point is `cx + doffs_px` (Middlebury's `doffs`).
    pub fn ideal_rectified(
        image_width: u32,
        image_height: u32,
        f_px: f64,
        cx: f64,
        cy: f64,
        baseline_m: f64,
        doffs_px: f64,
    ) -> Result<Self> {
        if !(baseline_m.is_finite() && baseline_m > 0.0) {
            return Err(StereoError::InvalidRig(format!(
                "baseline must be > 0 m, got {baseline_m}"
            )));
        }
        let left = CameraIntrinsics::ideal(f_px, cx, cy);
        let right = CameraIntrinsics::ideal(f_px, cx + doffs_px, cy);
        let p1 = Matrix3x4::new(f_px, 0.0, cx, 0.0, 0.0, f_px, cy, 0.0, 0.0, 0.0, 1.0, 0.0);
        let p2 = Matrix3x4::new(
            f_px,
            0.0,
            cx + doffs_px,
            -f_px * baseline_m,
            0.0,
            f_px,
            cy,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        );
        let rig = Self {
            image_width,
            image_height,
            left,
            right,
            r: Matrix3::identity(),
            t_m: Vector3::new(-baseline_m, 0.0, 0.0),
            rect: Rectification {
                r1: Matrix3::identity(),
                r2: Matrix3::identity(),
                p1,
                p2,
                q: q_from_projections(&p1, &p2),
            },
            pixel_pitch_m: None,
        };
        rig.validate()?;
        Ok(rig)
    }

    /// Check that the rig is usable: sizes, matrices, a non-zero baseline and a consistent Q.
    pub fn validate(&self) -> Result<()> {
        if self.image_width == 0 || self.image_height == 0 {
            return Err(StereoError::InvalidRig("image size is zero".into()));
        }
        self.left.validate("left")?;
        self.right.validate("right")?;
        let rt_ok = (self.r.transpose() * self.r - Matrix3::identity())
            .abs()
            .max()
            < 1e-6
            && self.r.determinant() > 0.0;
        if !rt_ok {
            return Err(StereoError::InvalidRig("R is not a rotation matrix".into()));
        }
        if !(self.t_m.norm() > 0.0 && self.t_m.iter().all(|v| v.is_finite())) {
            return Err(StereoError::InvalidRig(
                "T is zero or not finite: the cameras must be apart".into(),
            ));
        }
        let f = self.rect.p1[(0, 0)];
        if !(f > 0.0 && self.rect.p2[(0, 3)].abs() > 0.0 || self.rect.p2[(1, 3)].abs() > 0.0) {
            return Err(StereoError::InvalidRig(
                "P1/P2 do not describe a rectified pair (P2 has no baseline term)".into(),
            ));
        }
        Ok(())
    }

    /// Baseline |T| in metres.
    pub fn baseline_m(&self) -> f64 {
        self.t_m.norm()
    }

    /// Rectified focal length in pixels (P1[0,0]).
    pub fn focal_px(&self) -> f64 {
        self.rect.p1[(0, 0)]
    }

    /// Rectified principal point (cx, cy) of the left camera in pixels (P1's third column).
    pub fn principal_point_rect(&self) -> (f64, f64) {
        (self.rect.p1[(0, 2)], self.rect.p1[(1, 2)])
    }

    /// Rectified focal length in metres, when the pixel pitch is known.
    pub fn focal_m(&self) -> Option<f64> {
        self.pixel_pitch_m.map(|p| p * self.focal_px())
    }

    /// Whether the rectified pair is side by side (horizontal epipolar lines); vertical rigs are rare but legal.
    pub fn is_horizontal(&self) -> bool {
        self.rect.p2[(0, 3)].abs() >= self.rect.p2[(1, 3)].abs()
    }

    /// `rect_from_left_cam`: rotates points from the physical left camera into the rectified left frame.
    pub fn rect_from_left_cam(&self) -> Matrix3<f64> {
        self.rect.r1
    }

    /// 3-D point in the rectified left frame for rectified pixel (u, v) with disparity d = u_left − u_right.
    /// `None` for a disparity at or beyond infinity.
    pub fn disparity_to_point_rect(&self, u: f64, v: f64, d: f64) -> Option<Point3<f64>> {
        let h = self.rect.q * Vector4::new(u, v, d, 1.0);
        if h.w.abs() < 1e-12 || !h.iter().all(|x| x.is_finite()) {
            return None;
        }
        let p = Point3::new(h.x / h.w, h.y / h.w, h.z / h.w);
        (p.z > 0.0).then_some(p)
    }

    /// Depth (Z in the rectified frame, metres) for a disparity; `None` at or beyond infinity.
    pub fn depth_from_disparity_m(&self, d: f64) -> Option<f64> {
        let q = &self.rect.q;
        let w = q[(3, 2)] * d + q[(3, 3)];
        let z = q[(2, 3)] / w;
        (w.abs() > 1e-12 && z.is_finite() && z > 0.0).then_some(z)
    }

    /// Disparity that a point at depth `z_m` has (inverse of [`Self::depth_from_disparity_m`]).
    pub fn disparity_from_depth(&self, z_m: f64) -> f64 {
        let q = &self.rect.q;
        (q[(2, 3)] / z_m - q[(3, 3)]) / q[(3, 2)]
    }

    /// Rectified left pixel of a point in the rectified frame.
    pub fn project_rect_left(&self, point_in_rect: &Point3<f64>) -> Option<Point2<f64>> {
        project_p(&self.rect.p1, point_in_rect)
    }

    /// Rectified right pixel of a point in the rectified (left) frame.
    pub fn project_rect_right(&self, point_in_rect: &Point3<f64>) -> Option<Point2<f64>> {
        project_p(&self.rect.p2, point_in_rect)
    }

    /// Raw left pixel (with distortion) of a point in the physical left camera frame.
    pub fn project_left(&self, point_in_left_cam: &Point3<f64>) -> Option<Point2<f64>> {
        self.left.project(point_in_left_cam)
    }

    /// Raw right pixel (with distortion) of a point in the physical left camera frame.
    pub fn project_right(&self, point_in_left_cam: &Point3<f64>) -> Option<Point2<f64>> {
        let p_right = self.r * point_in_left_cam.coords + self.t_m;
        self.right.project(&Point3::from(p_right))
    }

    /// Raw left pixel → rectified left pixel.
    pub fn rectify_left_pixel(&self, px: &Point2<f64>) -> Option<Point2<f64>> {
        let (x, y) = self.left.normalize(px);
        let ray = self.rect.r1 * Vector3::new(x, y, 1.0);
        project_p(&self.rect.p1, &Point3::from(ray))
    }

    /// Raw right pixel → rectified right pixel.
    pub fn rectify_right_pixel(&self, px: &Point2<f64>) -> Option<Point2<f64>> {
        let (x, y) = self.right.normalize(px);
        let ray = self.rect.r2 * Vector3::new(x, y, 1.0);
        // P2 without its baseline column maps a rectified-right ray to its pixel.
        let k = self.rect.p2.fixed_view::<3, 3>(0, 0).into_owned();
        let h = k * ray;
        (h.z > 1e-12).then(|| Point2::new(h.x / h.z, h.y / h.z))
    }

    /// General two-view triangulation of a match given in raw (distorted) pixels: undistort, linear (DLT)
    /// triangulation in normalised coordinates, then reprojection errors in both raw images.
    pub fn triangulate(
        &self,
        px_left: &Point2<f64>,
        px_right: &Point2<f64>,
    ) -> Option<Triangulated> {
        let (xl, yl) = self.left.normalize(px_left);
        let (xr, yr) = self.right.normalize(px_right);
        let pl = Matrix3x4::identity();
        let mut pr = Matrix3x4::zeros();
        pr.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.r);
        pr.set_column(3, &self.t_m);
        let x = dlt(&pl, (xl, yl), &pr, (xr, yr))?;
        let in_right = self.r * x.coords + self.t_m;
        let in_front = x.z > 0.0 && in_right.z > 0.0;
        let err = |proj: Option<Point2<f64>>, px: &Point2<f64>| {
            proj.map_or(f64::INFINITY, |p| (p - px).norm())
        };
        Some(Triangulated {
            point_in_left_cam: x,
            point_in_rect: Point3::from(self.rect.r1 * x.coords),
            reproj_err_left_px: err(self.project_left(&x), px_left),
            reproj_err_right_px: err(self.project_right(&x), px_right),
            in_front,
        })
    }

    /// Triangulation of a match given in rectified pixels (any residual row offset is absorbed by the DLT).
    pub fn triangulate_rectified(
        &self,
        px_left: &Point2<f64>,
        px_right: &Point2<f64>,
    ) -> Option<Triangulated> {
        let x = dlt(
            &self.rect.p1,
            (px_left.x, px_left.y),
            &self.rect.p2,
            (px_right.x, px_right.y),
        )?;
        let err = |proj: Option<Point2<f64>>, px: &Point2<f64>| {
            proj.map_or(f64::INFINITY, |p| (p - px).norm())
        };
        let point_in_left_cam = Point3::from(self.rect.r1.transpose() * x.coords);
        Some(Triangulated {
            point_in_left_cam,
            point_in_rect: x,
            reproj_err_left_px: err(self.project_rect_left(&x), px_left),
            reproj_err_right_px: err(self.project_rect_right(&x), px_right),
            in_front: x.z > 0.0,
        })
    }

    /// The same rig for images resized by `s` (e.g. 0.5 for half resolution).
    pub fn scaled(&self, s: f64) -> Result<Self> {
        if !(s.is_finite() && s > 0.0) {
            return Err(StereoError::InvalidRig(format!(
                "scale must be > 0, got {s}"
            )));
        }
        let scale_k = |k: &Matrix3<f64>| {
            let mut k = *k;
            for c in 0..3 {
                k[(0, c)] *= s;
                k[(1, c)] *= s;
            }
            k
        };
        let scale_p = |p: &Matrix3x4<f64>| {
            let mut p = *p;
            for c in 0..4 {
                p[(0, c)] *= s;
                p[(1, c)] *= s;
            }
            p
        };
        // Pixel centres: OpenCV puts pixel i at coordinate i, so resizing maps x → s·(x + 0.5) − 0.5.
        let shift = 0.5 * s - 0.5;
        let mut left = self.left.clone();
        let mut right = self.right.clone();
        left.k = scale_k(&left.k);
        right.k = scale_k(&right.k);
        left.k[(0, 2)] += shift;
        left.k[(1, 2)] += shift;
        right.k[(0, 2)] += shift;
        right.k[(1, 2)] += shift;
        let mut p1 = scale_p(&self.rect.p1);
        let mut p2 = scale_p(&self.rect.p2);
        for p in [&mut p1, &mut p2] {
            p[(0, 2)] += shift;
            p[(1, 2)] += shift;
        }
        let rig = Self {
            image_width: ((self.image_width as f64) * s).round().max(1.0) as u32,
            image_height: ((self.image_height as f64) * s).round().max(1.0) as u32,
            left,
            right,
            r: self.r,
            t_m: self.t_m,
            rect: Rectification {
                r1: self.rect.r1,
                r2: self.rect.r2,
                p1,
                p2,
                q: q_from_projections(&p1, &p2),
            },
            pixel_pitch_m: self.pixel_pitch_m.map(|p| p / s),
        };
        rig.validate()?;
        Ok(rig)
    }

    /// Undistort/rectify remap tables for both cameras (CV_16SC2 fixed-point maps: fastest `remap`).
    pub fn rectifier(&self) -> Result<Rectifier> {
        let size = Size::new(self.image_width as i32, self.image_height as i32);
        let mut maps = Vec::with_capacity(2);
        let k2_rect = self.rect.p2.fixed_view::<3, 3>(0, 0).into_owned();
        for (cam, r, p) in [
            (
                &self.left,
                &self.rect.r1,
                self.rect.p1.fixed_view::<3, 3>(0, 0).into_owned(),
            ),
            (&self.right, &self.rect.r2, k2_rect),
        ] {
            let (mut m1, mut m2) = (Mat::default(), Mat::default());
            calib3d::init_undistort_rectify_map(
                &cvx::from_smatrix(&cam.k)?,
                &cvx::from_slice_row(&cam.dist)?,
                &cvx::from_smatrix(r)?,
                &cvx::from_smatrix(&p)?,
                size,
                CV_16SC2,
                &mut m1,
                &mut m2,
            )?;
            maps.push((m1, m2));
        }
        let mut it = maps.into_iter();
        let (Some(l), Some(r)) = (it.next(), it.next()) else {
            unreachable!("two maps were pushed");
        };
        Ok(Rectifier {
            size,
            left: l,
            right: r,
        })
    }
}

/// Precomputed remap tables of a rig; cheap to share between threads behind an `Arc`.
pub struct Rectifier {
    size: Size,
    left: (Mat, Mat),
    right: (Mat, Mat),
}

impl Rectifier {
    /// Rectify a raw image pair (any type `remap` accepts). Both must have the rig's image size.
    /// The two remaps run in parallel (each is one pass over a full-resolution image).
    pub fn rectify_pair(&self, left: &Mat, right: &Mat) -> Result<(Mat, Mat)> {
        let (l, r) = rayon::join(
            || self.rectify_one(left, &self.left, "left"),
            || self.rectify_one(right, &self.right, "right"),
        );
        Ok((l?, r?))
    }

    pub fn rectify_left(&self, img: &Mat) -> Result<Mat> {
        self.rectify_one(img, &self.left, "left")
    }

    pub fn rectify_right(&self, img: &Mat) -> Result<Mat> {
        self.rectify_one(img, &self.right, "right")
    }

    fn rectify_one(&self, img: &Mat, maps: &(Mat, Mat), which: &str) -> Result<Mat> {
        let s = img.size()?;
        if s != self.size {
            return Err(StereoError::ImageSize {
                path: which.into(),
                got_w: s.width,
                got_h: s.height,
                expected_w: self.size.width,
                expected_h: self.size.height,
            });
        }
        let mut out = Mat::default();
        imgproc::remap(
            img,
            &mut out,
            &maps.0,
            &maps.1,
            imgproc::INTER_LINEAR,
            BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        Ok(out)
    }
}

fn project_p(p: &Matrix3x4<f64>, x: &Point3<f64>) -> Option<Point2<f64>> {
    let h = p * x.to_homogeneous();
    (h.z > 1e-12).then(|| Point2::new(h.x / h.z, h.y / h.z))
}

/// Linear triangulation from two 3×4 projections (Hartley & Zisserman §12.2), rows normalised for conditioning.
fn dlt(
    p1: &Matrix3x4<f64>,
    x1: (f64, f64),
    p2: &Matrix3x4<f64>,
    x2: (f64, f64),
) -> Option<Point3<f64>> {
    let mut a = Matrix4::zeros();
    let rows = [
        p1.row(2) * x1.0 - p1.row(0),
        p1.row(2) * x1.1 - p1.row(1),
        p2.row(2) * x2.0 - p2.row(0),
        p2.row(2) * x2.1 - p2.row(1),
    ];
    for (i, r) in rows.iter().enumerate() {
        let n = r.norm();
        if n == 0.0 {
            return None;
        }
        a.set_row(i, &(r / n));
    }
    let svd = a.svd(false, true);
    let v_t = svd.v_t?;
    // Smallest singular value's right vector; nalgebra does not sort, so pick it explicitly.
    let (imin, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let h = v_t.row(imin).transpose();
    if h[3].abs() < 1e-15 || !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some(Point3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]))
}

/// Q for a rectified horizontal pair, as `cv::stereoRectify` builds it (with CALIB_ZERO_DISPARITY semantics
/// generalised to cx1 ≠ cx2).
pub(crate) fn q_from_projections(p1: &Matrix3x4<f64>, p2: &Matrix3x4<f64>) -> Matrix4<f64> {
    let f = p1[(0, 0)];
    let (cx1, cy) = (p1[(0, 2)], p1[(1, 2)]);
    let cx2 = p2[(0, 2)];
    let tx = p2[(0, 3)] / p2[(0, 0)];
    Matrix4::new(
        1.0,
        0.0,
        0.0,
        -cx1, //
        0.0,
        1.0,
        0.0,
        -cy, //
        0.0,
        0.0,
        0.0,
        f, //
        0.0,
        0.0,
        -1.0 / tx,
        (cx1 - cx2) / tx,
    )
}

fn compute_rectification(
    w: u32,
    h: u32,
    left: &CameraIntrinsics,
    right: &CameraIntrinsics,
    r: &Matrix3<f64>,
    t_m: &Vector3<f64>,
    alpha: f64,
) -> Result<Rectification> {
    let size = Size::new(w as i32, h as i32);
    let (mut r1, mut r2, mut p1, mut p2, mut q) = (
        Mat::default(),
        Mat::default(),
        Mat::default(),
        Mat::default(),
        Mat::default(),
    );
    let (mut roi1, mut roi2) = (Rect::default(), Rect::default());
    calib3d::stereo_rectify(
        &cvx::from_smatrix(&left.k)?,
        &cvx::from_slice_row(&left.dist)?,
        &cvx::from_smatrix(&right.k)?,
        &cvx::from_slice_row(&right.dist)?,
        size,
        &cvx::from_smatrix(r)?,
        &cvx::from_smatrix(t_m)?,
        &mut r1,
        &mut r2,
        &mut p1,
        &mut p2,
        &mut q,
        calib3d::CALIB_ZERO_DISPARITY,
        alpha,
        size,
        Some(&mut roi1),
        Some(&mut roi2),
    )?;
    Ok(Rectification {
        r1: cvx::to_smatrix(&r1)?,
        r2: cvx::to_smatrix(&r2)?,
        p1: cvx::to_smatrix(&p1)?,
        p2: cvx::to_smatrix(&p2)?,
        q: cvx::to_smatrix(&q)?,
    })
}
